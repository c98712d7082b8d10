// Reference MikkTSpace tangents for tests/test_tangents.py, from the npm package
// `mikktspace` (WebAssembly build of gltf-rs/mikktspace), pinned in
// prep/gltf/validator/package.json and installed into <repo>/.tools.
//
// Usage: node tests/mikk.mjs IN OUT
//   IN:  little-endian uint32 k (corners, 3 per triangle, unindexed), then float32
//        positions (3k), normals (3k), texcoords (2k).
//   OUT: float32 tangents (4k) exactly as generateTangents returns them (MikkTSpace's own
//        w sign, not flipped for glTF).
// The package folder comes from $PREP_MIKKTSPACE_MODULE (the test sets it).
import { createRequire } from 'node:module';
import { readFileSync, writeFileSync } from 'node:fs';

const require = createRequire(import.meta.url);
const { generateTangents } = require(process.env.PREP_MIKKTSPACE_MODULE);

const [input, output] = process.argv.slice(2);
const buf = readFileSync(input);
const k = buf.readUInt32LE(0);
// Copy into a fresh, aligned buffer: Float32Array views need 4-byte alignment.
const data = new Float32Array(buf.buffer.slice(buf.byteOffset + 4, buf.byteOffset + 4 + 32 * k));
const positions = data.subarray(0, 3 * k);
const normals = data.subarray(3 * k, 6 * k);
const uvs = data.subarray(6 * k, 8 * k);
const tangents = generateTangents(positions, normals, uvs);
if (tangents.length !== 4 * k) {
  console.error(`generateTangents returned ${tangents.length} floats for ${k} corners`);
  process.exit(1);
}
writeFileSync(output, Buffer.from(tangents.buffer, tangents.byteOffset, tangents.byteLength));

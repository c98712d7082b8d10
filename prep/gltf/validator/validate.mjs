// Validate glTF/GLB files with the Khronos glTF-Validator, all in one node process.
//
// In:  file paths on argv; env PREP_GLTF_VALIDATOR_MODULE = the gltf-validator package
//      directory (prep/validate.py resolves it; defaults to <repo>/.tools/node_modules/...),
//      env PREP_GLTF_VALIDATOR_MAX_ISSUES (default 200; 0 = unlimited).
// Out: one JSON document on stdout, files in argv order (a list, not keyed by path, so
//      names that aren't valid UTF-8 can't break the mapping):
//      {"validator": "<version>", "files": [{path, numErrors, numWarnings, numInfos,
//       numHints, truncated, messages: [{code, message, severity, pointer?, offset?}],
//       info}]}
//      Exit status 0 whenever every file was attempted (an unreadable file is reported as
//      one error in its own entry), 2 for usage errors or when the validator can't load.
//
// One process for all files because starting node + the 300 kB dart2js bundle costs far
// more than validating a typical part.

import { createRequire } from 'node:module';
import { readFile } from 'node:fs/promises';
import path from 'node:path';
import { fileURLToPath } from 'node:url';

const here = path.dirname(fileURLToPath(import.meta.url));
const modulePath = process.env.PREP_GLTF_VALIDATOR_MODULE
  || path.resolve(here, '..', '..', '.tools', 'node_modules', 'gltf-validator');
const maxIssues = Number.parseInt(process.env.PREP_GLTF_VALIDATOR_MAX_ISSUES ?? '200', 10);

function fail(message) {
  process.stderr.write(`validate.mjs: ${message}\n`);
  process.exit(2);
}

const files = process.argv.slice(2);
if (files.length === 0) fail('usage: node validate.mjs FILE.glb|FILE.gltf ...');
if (!Number.isInteger(maxIssues) || maxIssues < 0) {
  fail('PREP_GLTF_VALIDATOR_MAX_ISSUES must be an integer >= 0');
}

let validator;
try {
  // The package is CommonJS (dart2js output); createRequire lets an ES module load it
  // from an arbitrary directory, which is not on this script's own resolution path.
  validator = createRequire(import.meta.url)(modulePath);
} catch (err) {
  fail(`cannot load gltf-validator from ${modulePath}: ${err.message.split('\n')[0]}`);
}

function summarise(file, report) {
  const issues = report.issues;
  return {
    path: file,
    numErrors: issues.numErrors,
    numWarnings: issues.numWarnings,
    numInfos: issues.numInfos,
    numHints: issues.numHints,
    truncated: issues.truncated,
    messages: issues.messages,
    info: report.info ?? null,
  };
}

function ioFailure(file, code, message) {
  return {
    path: file,
    numErrors: 1, numWarnings: 0, numInfos: 0, numHints: 0, truncated: false,
    messages: [{ code, message: String(message).split('\n')[0], severity: 0 }],
    info: null,
  };
}

const results = [];
for (const file of files) {
  let bytes;
  try {
    bytes = await readFile(file);
  } catch (err) {
    results.push(ioFailure(file, 'IO_ERROR', err.message));
    continue;
  }
  const baseDir = path.dirname(path.resolve(file));
  try {
    const report = await validator.validateBytes(new Uint8Array(bytes), {
      uri: path.basename(file),
      maxIssues,
      writeTimestamp: false, // keeps the report reproducible
      // External .bin/.png next to a .gltf; the validator handles data: URIs itself.
      externalResourceFunction: (uri) => readFile(path.resolve(baseDir, decodeURIComponent(uri)))
        .then((data) => new Uint8Array(data)),
    });
    results.push(summarise(file, report));
  } catch (err) {
    // Rejection means the validator could not even detect glTF or GLB.
    results.push(ioFailure(file, 'VALIDATOR_REJECTED', err));
  }
}

process.stdout.write(JSON.stringify({ validator: validator.version(), files: results }) + '\n');

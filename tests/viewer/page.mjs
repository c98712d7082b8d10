// Browser side of the viewer test: runs inside headless Chromium, served by
// three_render.mjs from http://prep.test/ (three's modules come through the page's
// import map, the model from /model/).
//
// In:  window.prepRender({url, size}) called by the driver: `url` of a .glb/.gltf on
//      prep.test, `size` the square canvas edge in pixels.
// Out: a plain-JSON object (see the driver's docstring): WebGL renderer string, image
//      statistics of one frame, the loaded materials with the properties GLTFLoader set
//      from the KHR extensions, which glTF mesh each three.js Mesh came from, the triangles
//      and world-space box of the decoded geometry, and a PNG of the frame as a data URL.
//      GLTFLoader gets three's MeshoptDecoder, so EXT_meshopt_compression files load too.

import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { MeshoptDecoder } from 'three/addons/libs/meshopt_decoder.module.js';
import { RoomEnvironment } from 'three/addons/environments/RoomEnvironment.js';

// Magenta-ish clear colour: far from the greys, reds and blacks CAD parts come in, so a
// part pixel is rarely mistaken for background.
const CLEAR = 0x7f007f;
// A pixel is foreground when any channel differs from the measured background by more
// than this (0..255); SwiftShader writes the clear colour exactly, so 2 only absorbs
// rounding in the readback.
const BG_TOLERANCE = 2;

function readPixels(gl, size) {
  const px = new Uint8Array(size * size * 4);
  gl.readPixels(0, 0, size, size, gl.RGBA, gl.UNSIGNED_BYTE, px);
  return px;
}

function imageStats(px, bg, size) {
  const n = size * size;
  const sum = [0, 0, 0], sum2 = [0, 0, 0];
  let fg = 0, lumaSum = 0, luma2 = 0;
  let x0 = size, y0 = size, x1 = -1, y1 = -1;
  for (let i = 0; i < n; i++) {
    const r = px[4 * i], g = px[4 * i + 1], b = px[4 * i + 2];
    sum[0] += r; sum[1] += g; sum[2] += b;
    sum2[0] += r * r; sum2[1] += g * g; sum2[2] += b * b;
    const isFg = Math.abs(r - bg[0]) > BG_TOLERANCE || Math.abs(g - bg[1]) > BG_TOLERANCE
      || Math.abs(b - bg[2]) > BG_TOLERANCE;
    if (!isFg) continue;
    fg++;
    const l = 0.2126 * r + 0.7152 * g + 0.0722 * b;
    lumaSum += l; luma2 += l * l;
    // readPixels rows run bottom-up; report the box top-down like the PNG.
    const x = i % size, y = size - 1 - Math.floor(i / size);
    if (x < x0) x0 = x; if (x > x1) x1 = x;
    if (y < y0) y0 = y; if (y > y1) y1 = y;
  }
  const mean = sum.map((s) => s / n);
  const std = sum2.map((s, c) => Math.sqrt(Math.max(0, s / n - mean[c] ** 2)));
  const fgMean = fg ? lumaSum / fg : 0;
  return {
    width: size, height: size, background: bg,
    foreground_fraction: fg / n,
    mean_rgb: mean, std_rgb: std,
    // Shading variation inside the parts: a flat, unlit silhouette would have ~0 here.
    fg_luma_mean: fgMean,
    fg_luma_std: fg ? Math.sqrt(Math.max(0, luma2 / fg - fgMean ** 2)) : 0,
    fg_bbox: fg ? [x0, y0, x1, y1] : null,
  };
}

function num(v) {
  return typeof v === 'number' && Number.isFinite(v) ? v : null;
}

function describeMaterial(m, gltfIndex, json) {
  return {
    gltf_index: gltfIndex,
    gltf_name: gltfIndex != null ? (json.materials[gltfIndex].name ?? null) : null,
    name: m.name,
    type: m.type,
    // Absent on MeshStandardMaterial: null then, so "plain material" is visible as such.
    clearcoat: num(m.clearcoat),
    clearcoatRoughness: num(m.clearcoatRoughness),
    anisotropy: num(m.anisotropy),
    anisotropyRotation: num(m.anisotropyRotation),
    ior: num(m.ior),
    transmission: num(m.transmission),
    metalness: num(m.metalness),
    roughness: num(m.roughness),
    color: m.color ? m.color.getHexString() : null,
    normalMap: !!m.normalMap,
    clearcoatNormalMap: !!m.clearcoatNormalMap,
    anisotropyMap: !!m.anisotropyMap,
    map: !!m.map,
    flatShading: !!m.flatShading,
    // Extensions GLTFLoader does not know (e.g. prep's own) land here.
    unknown_extensions: Object.keys(m.userData?.gltfExtensions ?? {}),
  };
}

// The nearest ancestor (or self) GLTFLoader mapped to a glTF node: for a one-primitive
// mesh the Mesh is the node, for several primitives the Mesh sits under a Group node.
function nodeIndexOf(obj, assoc) {
  for (let o = obj; o; o = o.parent) {
    const a = assoc.get(o);
    if (a && a.nodes !== undefined) return a.nodes;
  }
  return null;
}

function fitCamera(root, aspect) {
  const box = new THREE.Box3().setFromObject(root);
  if (box.isEmpty()) throw new Error('the loaded scene has an empty bounding box');
  const sphere = box.getBoundingSphere(new THREE.Sphere());
  const r = Math.max(sphere.radius, 1e-6);
  const fov = 35;
  const camera = new THREE.PerspectiveCamera(fov, aspect, r / 100, r * 100);
  // Distance at which the bounding sphere just fits the vertical field of view, plus a
  // margin; from above and to the side so top faces and two sides are lit differently.
  const dist = (r / Math.sin(THREE.MathUtils.degToRad(fov / 2))) * 1.05;
  const dir = new THREE.Vector3(1.0, 0.8, 1.3).normalize();
  camera.position.copy(sphere.center).addScaledVector(dir, dist);
  camera.lookAt(sphere.center);
  camera.updateMatrixWorld();
  return { camera, box, sphere };
}

// World-space box and triangle count of what the index buffers draw, read from the decoded
// attributes (meshopt-decoded, dequantized by the normalized flag and the node transforms,
// instance matrices included). Box3.setFromObject would use the geometries' bounding boxes,
// which GLTFLoader builds from the accessors' min/max in the file, so it cannot see what
// decoding produced.
// Also per material name (the glTF material's; tools that rename nodes and meshes keep it),
// so a part that went wrong shows even where a bigger part sets the whole box.
function drawnGeometry(root) {
  const box = new THREE.Box3();
  const v = new THREE.Vector3();
  let triangles = 0;
  const byMaterial = {};
  root.updateMatrixWorld(true);
  root.traverse((o) => {
    if (!o.isMesh || !o.geometry.attributes.position) return;
    const pos = o.geometry.attributes.position, idx = o.geometry.index;
    const n = idx ? idx.count : pos.count;
    const worlds = [];
    if (o.isInstancedMesh) {
      for (let k = 0; k < o.count; k++) {
        const m = new THREE.Matrix4();
        o.getMatrixAt(k, m);
        worlds.push(m.premultiply(o.matrixWorld));
      }
    } else {
      worlds.push(o.matrixWorld);
    }
    triangles += Math.floor(n / 3) * worlds.length;
    const key = (Array.isArray(o.material) ? o.material[0] : o.material)?.name ?? '';
    const mat = byMaterial[key] ??= { triangles: 0, box: new THREE.Box3() };
    mat.triangles += Math.floor(n / 3) * worlds.length;
    const seen = new Uint8Array(pos.count);
    for (let i = 0; i < n; i++) {
      const j = idx ? idx.getX(i) : i;
      if (seen[j]) continue;
      seen[j] = 1;
      for (const w of worlds) {
        v.fromBufferAttribute(pos, j).applyMatrix4(w);
        box.expandByPoint(v);
        mat.box.expandByPoint(v);
      }
    }
  });
  const by_material = Object.fromEntries(Object.entries(byMaterial).map(([k, m]) => (
    [k, { triangles: m.triangles, min: m.box.min.toArray(), max: m.box.max.toArray() }])));
  return { triangles, min: box.min.toArray(), max: box.max.toArray(), by_material };
}

window.prepRender = async ({ url, size }) => {
  const canvas = document.createElement('canvas');
  canvas.width = size; canvas.height = size;
  document.body.appendChild(canvas);
  // preserveDrawingBuffer so toDataURL after readPixels still sees the frame; no MSAA so
  // edge pixels are either part or exact background.
  const renderer = new THREE.WebGLRenderer({ canvas, antialias: false, preserveDrawingBuffer: true });
  try {
    renderer.setPixelRatio(1);
    renderer.setSize(size, size, false);
    renderer.toneMapping = THREE.NeutralToneMapping;
    renderer.setClearColor(CLEAR, 1);
    const gl = renderer.getContext();
    const dbg = gl.getExtension('WEBGL_debug_renderer_info');
    const glRenderer = dbg ? gl.getParameter(dbg.UNMASKED_RENDERER_WEBGL) : gl.getParameter(gl.RENDERER);

    const scene = new THREE.Scene();
    // Image-based light: clearcoat and metals show almost nothing under a lone
    // directional light; the room gives them something to reflect.
    const pmrem = new THREE.PMREMGenerator(renderer);
    const room = new RoomEnvironment();
    scene.environment = pmrem.fromScene(room, 0.04).texture;
    room.dispose?.();
    pmrem.dispose();

    // The meshopt decoder reads EXT_meshopt_compression (prep's --compress meshopt,
    // gltfpack -c); its WASM is inlined, so nothing beyond three's modules is fetched.
    const gltf = await new GLTFLoader().setMeshoptDecoder(MeshoptDecoder).loadAsync(url);
    scene.add(gltf.scene);
    const { camera, box, sphere } = fitCamera(gltf.scene, 1);
    const sun = new THREE.DirectionalLight(0xffffff, 1.5);
    sun.position.copy(camera.position).add(new THREE.Vector3(0, sphere.radius, 0));
    sun.target.position.copy(sphere.center);
    scene.add(sun, sun.target);

    // Background as this pipeline actually writes it (clear colour after any output
    // conversion), from a frame with nothing in it.
    renderer.render(new THREE.Scene(), camera);
    const empty = readPixels(gl, size);
    const bg = [empty[0], empty[1], empty[2]];

    renderer.render(scene, camera);
    const px = readPixels(gl, size);
    const stats = imageStats(px, bg, size);
    const info = { calls: renderer.info.render.calls, triangles: renderer.info.render.triangles,
                   programs: renderer.info.programs ? renderer.info.programs.length : null };
    const png = canvas.toDataURL('image/png');

    const assoc = gltf.parser.associations;
    const json = gltf.parser.json;
    const materials = new Map();   // three uuid -> description
    const objects = [];
    const geometries = new Map();  // three geometry uuid -> users
    gltf.scene.traverse((o) => {
      if (!o.isMesh) return;
      const a = assoc.get(o) ?? {};
      const mats = Array.isArray(o.material) ? o.material : [o.material];
      for (const m of mats) {
        if (!materials.has(m.uuid)) materials.set(m.uuid, describeMaterial(m, assoc.get(m)?.materials ?? null, json));
      }
      const g = o.geometry;
      if (!geometries.has(g.uuid)) {
        geometries.set(g.uuid, {
          id: geometries.size,
          attributes: Object.keys(g.attributes).sort(),
          vertices: g.attributes.position ? g.attributes.position.count : 0,
          indices: g.index ? g.index.count : null,
          index_type: g.index ? g.index.array.constructor.name : null,
          users: 0, objects: [], materials: [],
        });
      }
      const gi = geometries.get(g.uuid);
      gi.users++;
      gi.objects.push(o.name);
      for (const m of mats) if (!gi.materials.includes(m.uuid)) gi.materials.push(m.uuid);
      objects.push({
        name: o.name,
        node: nodeIndexOf(o, assoc),
        mesh: a.meshes ?? null,
        mesh_name: a.meshes != null ? (json.meshes[a.meshes].name ?? null) : null,
        primitive: a.primitives ?? null,
        geometry: gi.id,
        materials: mats.map((m) => m.uuid),
        // EXT_mesh_gpu_instancing becomes one InstancedMesh drawing `count` copies.
        instances: o.isInstancedMesh ? o.count : 1,
      });
    });
    const matIds = new Map([...materials.keys()].map((u, i) => [u, i]));
    for (const o of objects) o.materials = o.materials.map((u) => matIds.get(u));
    const geoms = [...geometries.values()].map((g) => ({ ...g, materials: g.materials.map((u) => matIds.get(u)) }));

    // Per glTF mesh: how many nodes place it and whether those share one geometry (an
    // instanced part should be one GPU buffer drawn several times, not copies).
    const meshes = {};
    for (const o of objects) {
      if (o.mesh == null) continue;
      const m = meshes[o.mesh] ??= { index: o.mesh, name: o.mesh_name, nodes: [], geometries: [] };
      if (o.node != null && !m.nodes.includes(o.node)) m.nodes.push(o.node);
      if (!m.geometries.includes(o.geometry)) m.geometries.push(o.geometry);
    }

    return {
      three_revision: THREE.REVISION,
      gl_renderer: glRenderer,
      image: stats,
      render_info: info,
      bounds: { min: box.min.toArray(), max: box.max.toArray(), radius: sphere.radius },
      drawn: drawnGeometry(gltf.scene),
      extensions_used: json.extensionsUsed ?? [],
      materials: [...materials.values()],
      geometries: geoms,
      meshes: Object.values(meshes).map((m) => ({ ...m, node_count: m.nodes.length })),
      objects,
      png,
    };
  } finally {
    renderer.dispose();
  }
};

window.prepReady = true;

// Render a glTF file with three.js's GLTFLoader in headless Chromium and report what the
// viewer made of it. Used by tests/test_viewer.py.
//
// Usage: node tests/viewer/three_render.mjs MODEL.glb|MODEL.gltf [--size N] [--png OUT.png]
//            [--timeout SECONDS] [--tools DIR] [--chromium PATH]
//   --size      square canvas edge, pixels (default 256)
//   --png       also write the rendered frame there
//   --timeout   whole-run limit, seconds (default 60)
//   --tools     npm prefix holding node_modules/three and node_modules/playwright-core
//               (default: <repo>/.tools, where `make test` installs them)
//   --chromium  browser binary (default /usr/bin/chromium, Debian's package)
//
// Out: one JSON line on stdout. On success {"ok": true, "three_revision", "gl_renderer",
//      "image": {width, height, background, foreground_fraction, mean_rgb, std_rgb,
//      fg_luma_mean, fg_luma_std, fg_bbox}, "materials": [{name, type, clearcoat,
//      clearcoatRoughness, anisotropy, anisotropyRotation, ior, transmission, metalness,
//      roughness, normalMap, clearcoatNormalMap, ...}], "geometries": [{id, users, objects,
//      materials, attributes, ...}], "meshes": [{index, name, nodes, node_count,
//      geometries}], "objects": [...], "bounds": {min, max, radius} (from the accessors'
//      min/max, m), "drawn": {triangles, min, max, by_material: {name: {triangles, min,
//      max}}} (counted and measured on the decoded vertex and index data, world space, m),
//      "png": path|null, "console": [{type, text}],
//      "page_errors": [...], "failed_requests": [...], "seconds"}; pixel values are 0..255.
//      On failure {"ok": false, "error": "...", plus whatever was collected}.
//      Exit 0 on success, 1 when loading or rendering failed, 2 for a bad setup (no
//      chromium, no three, bad arguments), 3 on timeout.
//
// No web server: every request to http://prep.test/ is answered by page.route from files
// on disk (Chromium refuses ES-module imports from file:// pages). The page's GLTFLoader has
// three's MeshoptDecoder (/three/examples/jsm/libs/meshopt_decoder.module.js, its WASM
// inlined), so EXT_meshopt_compression files (prep --compress meshopt, gltfpack -c) load.

import { readFileSync, existsSync, writeFileSync, statSync } from 'node:fs';
import path from 'node:path';
import { fileURLToPath } from 'node:url';

import { CHROMIUM_ARGS, COMMON_DEFAULTS, COMMON_FLAGS, loadChromium, parseFlags, startRun } from './harness.mjs';

const HERE = path.dirname(fileURLToPath(import.meta.url));
const ORIGIN = 'http://prep.test';

const MIME = {
  '.js': 'text/javascript', '.mjs': 'text/javascript', '.html': 'text/html',
  '.glb': 'model/gltf-binary', '.gltf': 'model/gltf+json', '.bin': 'application/octet-stream',
  '.png': 'image/png', '.jpg': 'image/jpeg', '.jpeg': 'image/jpeg', '.ktx2': 'image/ktx2',
};

const run = startRun({ ok: false, console: [], page_errors: [], failed_requests: [] });
const { out, finish } = run;

function parseArgs(argv) {
  const opts = parseFlags(argv, { ...COMMON_FLAGS, '--size': ['size', Number], '--png': ['png', String] },
                          { ...COMMON_DEFAULTS, size: 256, png: null, model: null }, 'model');
  if (!opts.model) throw new Error('usage: three_render.mjs MODEL.glb [--size N] [--png OUT] [--timeout S]');
  if (!Number.isInteger(opts.size) || opts.size < 8 || opts.size > 4096) throw new Error(`bad --size ${opts.size}`);
  if (!(opts.timeout > 0)) throw new Error(`bad --timeout ${opts.timeout}`);
  return opts;
}

// Resolve `rel` under `root` and refuse anything that escapes it (a request path is
// untrusted input even from our own page: a stray "../" must not read arbitrary files).
function inside(root, rel) {
  const p = path.resolve(root, '.' + path.sep + rel);
  return p === root || p.startsWith(root + path.sep) ? p : null;
}

function pageHtml(threeVersion) {
  // The import map lets the three.js addons' bare `import ... from 'three'` resolve.
  return `<!doctype html><html><head><meta charset="utf-8"><title>prep viewer test</title>
<script type="importmap">${JSON.stringify({ imports: {
    three: '/three/build/three.module.js', 'three/addons/': '/three/examples/jsm/' } })}</script>
</head><body style="margin:0;background:#000"><!-- three ${threeVersion} -->
<script type="module" src="/page.mjs"></script></body></html>`;
}

async function main() {
  let opts;
  try {
    opts = parseArgs(process.argv.slice(2));
  } catch (e) {
    return finish(2, { error: e.message });
  }
  run.limit(opts.timeout);

  const model = path.resolve(opts.model);
  if (!existsSync(model) || !statSync(model).isFile()) return finish(2, { error: `model not found: ${model}` });
  const tools = path.resolve(opts.tools);
  const threeDir = path.join(tools, 'node_modules', 'three');
  if (!existsSync(path.join(threeDir, 'package.json'))) {
    return finish(2, { error: `three.js not found in ${threeDir}; run make .tools/.installed` });
  }
  let chromium;
  try {
    chromium = loadChromium(tools, opts.chromium);
  } catch (e) {
    return finish(2, { error: e.message });
  }
  const threeVersion = JSON.parse(readFileSync(path.join(threeDir, 'package.json'), 'utf8')).version;
  out.three_version = threeVersion;

  const modelDir = path.dirname(model);
  const modelUrl = `${ORIGIN}/model/${encodeURIComponent(path.basename(model))}`;
  const fixed = {
    '/index.html': () => ({ body: pageHtml(threeVersion), type: 'text/html' }),
    '/page.mjs': () => ({ body: readFileSync(path.join(HERE, 'page.mjs')), type: 'text/javascript' }),
  };

  try {
    const browser = run.browser = await chromium.launch({
      executablePath: opts.chromium, headless: true, args: CHROMIUM_ARGS,
      timeout: Math.min(30000, opts.timeout * 1000),
    });
    const context = await browser.newContext({ viewport: { width: opts.size, height: opts.size } });
    const page = await context.newPage();
    page.on('console', (m) => {
      if (m.type() === 'error' || m.type() === 'warning') out.console.push({ type: m.type(), text: m.text() });
    });
    page.on('pageerror', (e) => out.page_errors.push(String(e && e.stack ? e.stack : e)));
    page.on('requestfailed', (r) => out.failed_requests.push(`${r.url()}: ${r.failure()?.errorText}`));
    // Anything not on prep.test (there should be nothing) is refused rather than fetched.
    await context.route((url) => !url.href.startsWith(ORIGIN + '/'), (route) => {
      out.failed_requests.push(`blocked ${route.request().url()}`);
      return route.abort('blockedbyclient');
    });
    await context.route(`${ORIGIN}/**`, (route) => {
      const url = new URL(route.request().url());
      const p = decodeURIComponent(url.pathname);
      let file = null;
      if (fixed[p]) {
        const { body, type } = fixed[p]();
        return route.fulfill({ status: 200, contentType: type, body });
      }
      if (p.startsWith('/three/')) file = inside(threeDir, p.slice('/three/'.length));
      else if (p.startsWith('/model/')) file = inside(modelDir, p.slice('/model/'.length));
      if (!file || !existsSync(file) || !statSync(file).isFile()) {
        out.failed_requests.push(`404 ${p}`);
        return route.fulfill({ status: 404, contentType: 'text/plain', body: `not found: ${p}` });
      }
      const type = MIME[path.extname(file).toLowerCase()] ?? 'application/octet-stream';
      return route.fulfill({ status: 200, contentType: type, body: readFileSync(file) });
    });

    const budget = () => Math.max(1000, opts.timeout * 1000 - run.elapsedMs());
    await page.goto(`${ORIGIN}/index.html`, { waitUntil: 'load', timeout: budget() });
    try {
      await page.waitForFunction(() => window.prepReady === true, null, { timeout: Math.min(20000, budget()) });
    } catch {
      return finish(1, { error: 'page module did not load (see page_errors / failed_requests)' });
    }
    let result;
    try {
      result = await page.evaluate((args) => window.prepRender(args), { url: modelUrl, size: opts.size });
    } catch (e) {
      return finish(1, { error: `render failed: ${e.message.split('\n')[0]}` });
    }
    const { png, ...rest } = result;
    let pngPath = null;
    if (opts.png && typeof png === 'string' && png.startsWith('data:image/png;base64,')) {
      pngPath = path.resolve(opts.png);
      writeFileSync(pngPath, Buffer.from(png.slice('data:image/png;base64,'.length), 'base64'));
    }
    return finish(0, { ok: true, ...rest, png: pngPath });
  } finally {
    await run.close();
  }
}

run.main(main);

// Drive report.html in headless Chromium from file://, as a person would open it from disk.
// Used by tests/test_report_view.py.
//
// Usage: node tests/viewer/report_page.mjs REPORT.html --steps STEPS.json --out DIR
//            [--width W] [--height H] [--timeout SECONDS] [--tools DIR] [--chromium PATH]
//   STEPS.json  a list of actions, run in order, each one object:
//                 {"open": key}                 window.prepViewer.open(key)
//                 {"click": key}                the part's 3D button in the table, then wait
//                                               for the view to say it is loaded
//                 {"overlay": mode}             prepViewer.setOverlay(mode)
//                 {"edges": bool}               prepViewer.setEdges(bool)
//                 {"lod": level}                prepViewer.setLod(level)
//                 {"worst": true}               prepViewer.showWorst()
//                 {"project": [x, y, z]}        prepViewer.project(...) -> [px, py]
//                 {"shot": name}                PNG of the canvas element -> DIR/name.png
//                 {"page": name}                PNG of the window -> DIR/name.png
//                 {"full": name}                PNG of the whole page, scrolled -> DIR/name.png
//                 {"layout": true}              page, table box and canvas sizes (CSS px), and
//                                               the URLs requested so far
//   --width/--height  the window in CSS pixels (default 1400 x 1000), device scale 1
//   --tools     npm prefix holding node_modules/playwright-core (default <repo>/.tools)
//   --chromium  browser binary (default /usr/bin/chromium, Debian's package)
//
// Out: one JSON line on stdout: {"ok", "steps": [{action, result | error}], "console":
//      [{type, text}] (errors and warnings), "page_errors", "requests" (every URL the page
//      asked for), "blocked" (those that were not file:// and were refused), "seconds"};
//      exit 0 when every step ran, 1 when one failed (the rest are skipped), 2 on a bad
//      setup, 3 on timeout. Pixels are judged by the Python test, not here.

import { readFileSync, existsSync, mkdirSync } from 'node:fs';
import path from 'node:path';
import { pathToFileURL } from 'node:url';

import { CHROMIUM_ARGS, COMMON_DEFAULTS, COMMON_FLAGS, loadChromium, parseFlags, startRun } from './harness.mjs';

const run = startRun({ ok: false, steps: [], console: [], page_errors: [], requests: [], blocked: [] });
const { out, finish } = run;

function parseArgs(argv) {
  const o = parseFlags(argv, { ...COMMON_FLAGS, '--steps': ['steps', String], '--out': ['out', String],
                               '--width': ['width', Number], '--height': ['height', Number] },
                       { ...COMMON_DEFAULTS, html: null, steps: null, out: null, width: 1400, height: 1000 }, 'html');
  if (!o.html || !o.steps || !o.out) throw new Error('usage: report_page.mjs REPORT.html --steps STEPS.json --out DIR');
  if (!(o.width >= 200 && o.height >= 200)) throw new Error('bad --width/--height');
  return o;
}

async function step(page, s, o) {
  const api = (fn, arg) => page.evaluate(({ fn, arg }) => window.prepViewer[fn](arg), { fn, arg });
  if ('open' in s) return api('open', s.open);
  if ('click' in s) {
    await page.click(`button.view[data-part="${s.click}"]`);
    await page.waitForFunction((k) => window.prepViewer.summary()?.key === k, s.click, { timeout: 30000 });
    return page.evaluate(() => window.prepViewer.summary());
  }
  if ('overlay' in s) return api('setOverlay', s.overlay);
  if ('edges' in s) return api('setEdges', s.edges);
  if ('lod' in s) return api('setLod', s.lod);
  if ('worst' in s) return api('showWorst');
  if ('project' in s) return api('project', s.project);
  if ('shot' in s || 'page' in s || 'full' in s) {
    const file = path.join(o.out, `${s.shot ?? s.page ?? s.full}.png`);
    // Two animation frames: whatever the last call drew has reached the screen.
    await page.evaluate(() => new Promise((r) => requestAnimationFrame(() => requestAnimationFrame(r))));
    if ('shot' in s) await page.locator('#view-canvas').screenshot({ path: file });
    else await page.screenshot({ path: file, fullPage: 'full' in s });
    return file;
  }
  if ('layout' in s) {
    const lay = await page.evaluate(() => {
      const box = document.querySelector('.table-box');
      const canvas = document.getElementById('view-canvas');
      const r = (e) => e && e.getBoundingClientRect().toJSON();
      return {
        page_width: document.documentElement.scrollWidth, page_height: document.documentElement.scrollHeight,
        window_width: window.innerWidth, window_height: window.innerHeight,
        table_box: r(box), table_scroll_height: box && box.scrollHeight, canvas: r(canvas),
      };
    });
    return { ...lay, requests: out.requests.slice() }; // what the page has asked for so far
  }
  throw new Error(`unknown step ${JSON.stringify(s)}`);
}

async function main() {
  let o;
  try {
    o = parseArgs(process.argv.slice(2));
  } catch (e) {
    return finish(2, { error: e.message });
  }
  run.limit(o.timeout);

  const html = path.resolve(o.html);
  if (!existsSync(html)) return finish(2, { error: `no such page ${html}` });
  let chromium;
  try {
    chromium = loadChromium(o.tools, o.chromium);
  } catch (e) {
    return finish(2, { error: e.message });
  }
  const steps = JSON.parse(readFileSync(o.steps, 'utf8'));
  mkdirSync(o.out, { recursive: true });

  try {
    const browser = run.browser = await chromium.launch({
      executablePath: o.chromium, headless: true, args: CHROMIUM_ARGS, timeout: Math.min(30000, o.timeout * 1000),
    });
    const context = await browser.newContext({ viewport: { width: o.width, height: o.height }, deviceScaleFactor: 1 });
    const page = await context.newPage();
    page.on('console', (m) => {
      if (m.type() === 'error' || m.type() === 'warning') out.console.push({ type: m.type(), text: m.text() });
    });
    page.on('pageerror', (e) => out.page_errors.push(String(e && e.stack ? e.stack : e)));
    page.on('request', (r) => out.requests.push(r.url()));
    // No network: anything that is not a file on disk (or data inside the page) is refused.
    await context.route('**/*', (route) => {
      const url = route.request().url();
      if (url.startsWith('file:') || url.startsWith('data:') || url.startsWith('blob:')) return route.continue();
      out.blocked.push(url);
      return route.abort('blockedbyclient');
    });
    await page.goto(pathToFileURL(html).href, { waitUntil: 'load', timeout: 30000 });
    for (const s of steps) {
      try {
        out.steps.push({ action: s, result: await step(page, s, o) });
      } catch (e) {
        out.steps.push({ action: s, error: e.message.split('\n')[0] });
        return finish(1, { error: `step ${JSON.stringify(s)} failed: ${e.message.split('\n')[0]}` });
      }
    }
    return finish(0, { ok: true });
  } finally {
    await run.close();
  }
}

run.main(main);

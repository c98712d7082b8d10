// What the headless-Chromium drivers in this folder share: the browser's flags, loading
// playwright-core from the npm prefix `make` installs, the one-JSON-line result, the whole-run
// time limit, and the command-line flag parser.
// Used by three_render.mjs (tests/test_viewer.py) and report_page.mjs (tests/test_report_view.py).

import { createRequire } from 'node:module';
import { accessSync, constants } from 'node:fs';
import path from 'node:path';
import { fileURLToPath } from 'node:url';

export const REPO = path.resolve(path.dirname(fileURLToPath(import.meta.url)), '..', '..');

// Flags checked on these machines (shared/NOTES.md): WebGL2 through ANGLE on SwiftShader, no
// GPU; the rest keep Chromium from phoning home or showing first-run UI. Playwright's launch()
// gives each run a fresh temporary profile (user-data-dir) itself. Pages from file:// may read
// other file:// pages only with --allow-file-access-from-files, which stays off: the report
// must not need it.
export const CHROMIUM_ARGS = [
  '--no-sandbox',
  '--use-angle=swiftshader',
  '--enable-unsafe-swiftshader',
  '--disable-background-networking',
  '--disable-component-update',
  '--disable-sync',
  '--no-first-run',
];

// The run's result: `out` collects fields, `finish(code, fields)` prints it once as one JSON
// line on stdout (with the seconds taken) and sets the exit code.
export function startRun(out) {
  const started = Date.now();
  let finished = false;
  const run = {
    out,
    browser: null,
    elapsedMs: () => Date.now() - started,
    finish(code, fields = {}) {
      if (finished) return;
      finished = true;
      Object.assign(out, fields, { seconds: (Date.now() - started) / 1000 });
      process.stdout.write(JSON.stringify(out) + '\n');
      process.exitCode = code;
    },
    // Exit 3 after `seconds`, whatever the page is doing. Closing can hang on a wedged
    // browser, so the process exits regardless once it has had a moment.
    limit(seconds) {
      const timer = setTimeout(async () => {
        run.finish(3, { error: `timed out after ${seconds} s` });
        setTimeout(() => process.exit(3), 5000).unref();
        try { if (run.browser) await run.browser.close(); } catch { /* already gone */ }
        process.exit(3);
      }, seconds * 1000);
      timer.unref();
      run.timer = timer;
    },
    // The time limit off and the browser closed, whatever happened before.
    async close() {
      clearTimeout(run.timer);
      if (run.browser) {
        try { await run.browser.close(); } catch { /* already gone */ }
      }
    },
    // Run the driver's `main`; anything it throws is exit 1 with the error's first line.
    main(body) {
      body().catch((e) => run.finish(1, { error: String(e && e.message ? e.message : e).split('\n')[0] }));
    },
  };
  return run;
}

// Parse `argv` by `spec`: {'--flag': [key, Number | String]}; the first bare argument goes to
// `positional`. Throws on an unknown flag, a missing value or a second bare argument.
export function parseFlags(argv, spec, defaults, positional) {
  const o = { ...defaults };
  for (let i = 0; i < argv.length; i++) {
    const a = argv[i];
    if (a in spec) {
      if (i + 1 >= argv.length) throw new Error(`${a} needs a value`);
      const [key, kind] = spec[a];
      o[key] = kind(argv[++i]);
    } else if (a.startsWith('--')) throw new Error(`unknown option ${a}`);
    else if (o[positional] == null) o[positional] = a;
    else throw new Error(`unexpected argument ${a}`);
  }
  return o;
}

// The flags every driver takes, with their defaults.
export const COMMON_FLAGS = {
  '--timeout': ['timeout', Number],
  '--tools': ['tools', String],
  '--chromium': ['chromium', String],
};
export const COMMON_DEFAULTS = { timeout: 60, tools: path.join(REPO, '.tools'), chromium: '/usr/bin/chromium' };

// playwright-core's chromium from the npm prefix `tools`, once the browser binary is there;
// throws an Error whose message says what to install.
export function loadChromium(tools, chromiumPath) {
  try {
    accessSync(chromiumPath, constants.X_OK);
  } catch {
    throw new Error(`chromium not found at ${chromiumPath}; on Debian: apt-get install chromium (make test does this)`);
  }
  try {
    return createRequire(path.join(path.resolve(tools), 'package.json'))('playwright-core').chromium;
  } catch (e) {
    throw new Error(`playwright-core not loadable from ${tools}: ${e.message}; run make .tools/.installed`);
  }
}

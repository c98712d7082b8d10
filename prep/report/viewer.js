// report.html's 3D view: one converted file at a time, drawn by three.js.
//
// In:  the page's JSON block #prep-view-data (prep/report/html.py writes it):
//        {bundle: URL of report-assets/lib/three.js or null, problem: why no 3D view,
//         colors: prep.report.view.page_colors(), up_axis: "z"|"y",
//         parts: {key: {name, script, meshes: [{name, tolerance_mm, max_deviation_mm}]}}}
//      and, when a part is opened, its script report-assets/<key>.js, which sets
//      PREP_PARTS[key] = {glb: base64 GLB, inspect: the .inspect.json sidecar or null,
//      inspect_problem}. Scripts are added with <script src> on demand: a page opened from
//      file:// may not fetch() or import modules, and a 500-part run must not load all.
// Out: the view in #view-canvas with its panel (shading, edges, level of detail, tree of
//      nodes with visibility toggles, legend), and window.prepViewer, the page's API:
//        open(key) -> Promise<summary>        load and show one part
//        setOverlay('materials'|'plain'|'deviation')
//        setEdges(bool)                       open / non-manifold edge lines on or off
//        setLod(level)                        0 = full resolution, k = MSFT_lod level k
//        showWorst() -> Promise<summary>      camera onto the worst-measured triangle
//        project([x, y, z]) -> [px, py]       a point of the file's frame (mm, CAD axes,
//                                             before glTF's Y-up turn) to canvas CSS pixels
//        resetView()
// Units: glTF metres inside three.js; the sidecar's deviations in mm, coloured relative to
//        each mesh's tolerance (1.0 = the tolerance).

(function () {
  'use strict';

  const MM = 1e-3; // glTF metres per mm
  const dataEl = document.getElementById('prep-view-data');
  const DATA = dataEl ? JSON.parse(dataEl.textContent) : { parts: {}, problem: 'no view data in the page' };
  const C = DATA.colors || {};
  const el = (id) => document.getElementById(id);

  let P = null;          // window.PREP_THREE once the bundle is loaded
  let view = null;       // renderer, scene, camera, controls, materials shared by parts
  let part = null;       // the open part (see buildPart)
  let token = 0;         // the latest open(): an older one finishing late is dropped
  let frameQueued = false;
  const state = { overlay: 'materials', edges: true, lod: 0 };

  // ------------------------------------------------------------------ loading

  function loadScript(src) {
    return new Promise((resolve, reject) => {
      const s = document.createElement('script');
      s.src = src;
      s.onload = () => { s.remove(); resolve(); };
      s.onerror = () => { s.remove(); reject(new Error(`could not load ${decodeURIComponent(src)} (moved or deleted?)`)); };
      document.head.appendChild(s);
    });
  }

  async function ensureThree() {
    if (P) return P;
    if (!window.PREP_THREE) {
      if (!DATA.bundle) throw new Error(DATA.problem || 'no three.js bundle');
      await loadScript(DATA.bundle);
    }
    if (!window.PREP_THREE) throw new Error(`${DATA.bundle} did not define PREP_THREE`);
    P = window.PREP_THREE;
    return P;
  }

  function base64Bytes(b64) {
    const bin = atob(b64);
    const out = new Uint8Array(bin.length);
    for (let i = 0; i < bin.length; i++) out[i] = bin.charCodeAt(i);
    return out;
  }

  // A sidecar array {dtype: "float32", shape, base64}: little-endian whatever the host.
  function float32Array(a, what) {
    if (!a || a.dtype !== 'float32' || !Array.isArray(a.shape)) throw new Error(`${what}: not a float32 array`);
    const bytes = base64Bytes(a.base64 || '');
    const n = a.shape.reduce((x, y) => x * y, 1);
    if (bytes.length !== 4 * n) throw new Error(`${what}: ${bytes.length} bytes for shape [${a.shape}]`);
    const dv = new DataView(bytes.buffer);
    const out = new Float32Array(n);
    for (let i = 0; i < n; i++) out[i] = dv.getFloat32(4 * i, true);
    return out;
  }

  // ------------------------------------------------------------------ colours

  function srgb(c) { return new P.THREE.Color().setRGB(c[0] / 255, c[1] / 255, c[2] / 255, P.THREE.SRGBColorSpace); }

  // prep.report.view.deviation_rgb, the same arithmetic (sRGB 0..255).
  function deviationRgb(rel) {
    if (Number.isNaN(rel)) return C.unmeasured;
    if (rel > 1) return C.over_tolerance;
    const stops = C.viridis, n = stops.length - 1;
    const x = Math.max(rel, 0) * n;
    const lo = Math.min(Math.floor(x), n - 1), f = x - lo;
    return [0, 1, 2].map((k) => stops[lo][k] + (stops[lo + 1][k] - stops[lo][k]) * f);
  }

  // ------------------------------------------------------------------ the renderer

  function initView() {
    if (view) return view;
    const T = P.THREE;
    const canvas = el('view-canvas');
    const renderer = new T.WebGLRenderer({ canvas, antialias: true, preserveDrawingBuffer: true });
    renderer.setPixelRatio(window.devicePixelRatio || 1);
    const scene = new T.Scene();
    scene.background = srgb(C.background);
    const pmrem = new T.PMREMGenerator(renderer);
    const room = new P.RoomEnvironment();
    scene.environment = pmrem.fromScene(room, 0.04).texture;
    room.dispose?.();
    pmrem.dispose();
    const camera = new T.PerspectiveCamera(35, 1, 0.01, 100);
    // A headlight, so the plain (material-free) shading reads the form from any side.
    const light = new T.DirectionalLight(0xffffff, 0.6);
    light.position.set(0.3, 0.6, 1);
    camera.add(light);
    scene.add(camera);
    const controls = new P.OrbitControls(camera, canvas);
    controls.screenSpacePanning = true;
    controls.addEventListener('change', requestFrame);
    view = {
      renderer, scene, camera, controls,
      plain: {}, deviation: {}, lines: {},
      plainMaterial(s) {
        // Dimmed environment: with the headlight on top, a full-strength room saturates to white.
        return this.plain[s] ??= new T.MeshStandardMaterial({
          color: srgb(C.plain), roughness: 0.6, metalness: 0, side: s, envMapIntensity: 0.25 });
      },
      deviationMaterial(s) {
        // Unlit and not tone-mapped: the pixel is the map's colour, whatever the light.
        return this.deviation[s] ??= new T.MeshBasicMaterial({ vertexColors: true, side: s, toneMapped: false });
      },
      lineMaterial(kind) {
        return this.lines[kind] ??= new P.LineMaterial({
          color: srgb(C[kind]).getHex(), linewidth: C.edge_width_px, worldUnits: false,
          // On top of the surface, in the transparent pass after everything opaque.
          depthTest: false, depthWrite: false, transparent: true, toneMapped: false,
        });
      },
    };
    new ResizeObserver(resize).observe(canvas.parentElement);
    resize();
    return view;
  }

  function resize() {
    if (!view) return;
    const box = el('view-canvas').parentElement;
    const w = Math.max(1, box.clientWidth), h = Math.max(1, box.clientHeight);
    view.renderer.setSize(w, h, false);
    view.camera.aspect = w / h;
    view.camera.updateProjectionMatrix();
    for (const m of Object.values(view.lines)) m.resolution.set(w, h);
    render();
  }

  function render() {
    if (!view) return;
    view.renderer.render(view.scene, view.camera);
  }

  function requestFrame() {
    if (frameQueued) return;
    frameQueued = true;
    requestAnimationFrame(() => { frameQueued = false; render(); });
  }

  // ------------------------------------------------------------------ one part

  function disposePart() {
    if (!part) return;
    view.scene.remove(part.root);
    const seen = new Set();
    const drop = (x) => { if (x && !seen.has(x)) { seen.add(x); x.dispose(); } };
    part.root.traverse((o) => {
      drop(o.geometry);
      for (const m of [].concat(o.material || [])) {
        if (Object.values(view.plain).includes(m) || Object.values(view.deviation).includes(m)
            || Object.values(view.lines).includes(m)) continue;
        for (const v of Object.values(m)) if (v && v.isTexture) drop(v);
        drop(m);
      }
    });
    for (const d of part.meshes) { drop(d.geometry); drop(d.devGeometry); }
    part = null;
  }

  // Triangle offsets of each primitive inside its glTF mesh: the sidecar counts a mesh's
  // triangles over its primitives in order.
  function primitiveOffsets(json, meshIndex) {
    const offs = [0];
    for (const prim of json.meshes[meshIndex].primitives) {
      const n = prim.indices !== undefined ? json.accessors[prim.indices].count
        : json.accessors[prim.attributes.POSITION].count;
      offs.push(offs[offs.length - 1] + Math.floor(n / 3));
    }
    return offs;
  }

  function readInspect(blob, json) {
    const byMesh = new Map();
    const problems = [];
    if (!blob.inspect) return { byMesh, problem: blob.inspect_problem || 'no inspection data' };
    for (const m of blob.inspect.meshes) {
      try {
        if (!(m.mesh >= 0 && m.mesh < (json.meshes || []).length)) throw new Error(`mesh ${m.mesh} not in the glTF`);
        const dev = float32Array(m.triangle_deviation_mm, `${m.name}: triangle_deviation_mm`);
        const offs = primitiveOffsets(json, m.mesh);
        if (dev.length !== offs[offs.length - 1]) {
          throw new Error(`${m.name}: ${dev.length} deviations for ${offs[offs.length - 1]} triangles`);
        }
        byMesh.set(m.mesh, {
          entry: m, dev, offs, tol: m.tolerance_mm,
          open: float32Array(m.open_edges_m, `${m.name}: open_edges_m`),
          nonManifold: float32Array(m.non_manifold_edges_m, `${m.name}: non_manifold_edges_m`),
        });
      } catch (e) {
        problems.push(e.message);
      }
    }
    return { byMesh, problem: problems.length ? problems.join('; ') : null };
  }

  function nodeObjectsOf(root, assoc) {
    const out = new Map();
    root.traverse((o) => {
      const a = assoc.get(o);
      if (a && a.nodes !== undefined && !out.has(a.nodes)) out.set(a.nodes, o);
    });
    return out;
  }

  async function buildPart(key, info, blob) {
    const T = P.THREE;
    const gltf = await new Promise((resolve, reject) => {
      new P.GLTFLoader().setMeshoptDecoder(P.MeshoptDecoder).parse(base64Bytes(blob.glb).buffer, '', resolve,
        (e) => reject(new Error(`${info.name}: ${e && e.message ? e.message : e}`)));
    });
    const parser = gltf.parser, json = parser.json;
    const root = new T.Group();
    root.add(gltf.scene);
    const nodes = nodeObjectsOf(gltf.scene, parser.associations);

    // Coarser levels (MSFT_lod): GLTFLoader leaves them out of the scene; each is loaded
    // beside its full-resolution node, with the same transform, and shown by setLod.
    const lodSets = [];
    for (const [i, def] of (json.nodes || []).entries()) {
      const ids = def.extensions?.MSFT_lod?.ids;
      const base = nodes.get(i);
      if (!Array.isArray(ids) || !base || !base.parent) continue;
      const levels = [];
      for (const id of ids) {
        const o = await parser.getDependency('node', id);
        base.parent.add(o);
        levels.push(o);
      }
      lodSets.push({ node: i, base, levels });
    }

    const { byMesh, problem } = readInspect(blob, json);
    const lodOf = new Map();
    lodSets.forEach((s) => s.levels.forEach((o, k) => o.traverse((x) => lodOf.set(x, k + 1))));
    const meshes = [];
    root.traverse((o) => {
      if (!o.isMesh) return;
      const a = parser.associations.get(o) || {};
      let lod = 0;
      for (let x = o; x && !lod; x = x.parent) lod = lodOf.get(x) || 0;
      const ins = lod === 0 ? byMesh.get(a.meshes) : undefined;
      meshes.push({
        object: o, mesh: a.meshes, primitive: a.primitives ?? 0, lod,
        material: o.material, geometry: o.geometry, side: o.material.side,
        inspect: ins, devGeometry: null,
      });
    });

    // Edge lines: children of every node that draws the mesh (the sidecar's POSITION frame
    // is that node's frame), one geometry shared by all of them.
    const edges = [];
    for (const [meshIndex, ins] of byMesh) {
      for (const [kind, arr] of [['open_edge', ins.open], ['non_manifold_edge', ins.nonManifold]]) {
        if (!arr.length) continue;
        const g = new P.LineSegmentsGeometry();
        g.setPositions(arr);
        for (const [i, o] of nodes) {
          if (json.nodes[i].mesh !== meshIndex) continue;
          const line = new P.LineSegments2(g, view.lineMaterial(kind));
          line.renderOrder = 1000;
          line.userData.prepEdge = kind;
          o.add(line);
          edges.push(line);
        }
      }
    }
    resize(); // line materials made now need the canvas size

    return {
      key, info, gltf, root, json, nodes, lodSets, meshes, edges, byMesh,
      inspectProblem: problem, hidden: new Set(),
      levels: lodSets.reduce((n, s) => Math.max(n, s.levels.length), 0),
    };
  }

  function deviationGeometry(d) {
    if (d.devGeometry) return d.devGeometry;
    // Instances share one geometry: share its coloured copy too.
    const twin = part.meshes.find((x) => x !== d && x.geometry === d.geometry && x.devGeometry);
    if (twin) return (d.devGeometry = twin.devGeometry);
    const T = P.THREE, g = d.geometry, pos = g.attributes.position;
    const index = g.index ? g.index.array : null;
    const n = Math.floor((index ? index.length : pos.count) / 3);
    const xyz = new Float32Array(9 * n), rgb = new Float32Array(9 * n);
    const off = d.inspect.offs[d.primitive], tol = d.inspect.tol;
    const lin = new Map(); // sRGB triple -> linear, most triangles share few colours
    for (let t = 0; t < n; t++) {
      const dev = d.inspect.dev[off + t];
      const rel = Number.isNaN(dev) ? NaN : dev / tol;
      const c = deviationRgb(rel);
      const k = c.join(',');
      let l = lin.get(k);
      if (!l) { l = srgb(c); lin.set(k, l); }
      for (let v = 0; v < 3; v++) {
        const i = index ? index[3 * t + v] : 3 * t + v;
        const o = 9 * t + 3 * v;
        xyz[o] = pos.getX(i); xyz[o + 1] = pos.getY(i); xyz[o + 2] = pos.getZ(i);
        rgb[o] = l.r; rgb[o + 1] = l.g; rgb[o + 2] = l.b;
      }
    }
    const out = new T.BufferGeometry();
    out.setAttribute('position', new T.BufferAttribute(xyz, 3));
    out.setAttribute('color', new T.BufferAttribute(rgb, 3));
    out.computeBoundingSphere();
    d.devGeometry = out;
    return out;
  }

  // ------------------------------------------------------------------ what is shown

  function applyState() {
    if (!part) return;
    for (const d of part.meshes) {
      const o = d.object;
      if (state.overlay === 'materials') {
        o.material = d.material; o.geometry = d.geometry;
      } else if (state.overlay === 'deviation' && d.inspect) {
        o.material = view.deviationMaterial(d.side); o.geometry = deviationGeometry(d);
      } else if (state.overlay === 'deviation') {
        // Not measured (no sidecar entry, or a coarser level): the "not measured" grey.
        o.material = view.deviationMaterial(d.side);
        o.geometry = d.geometry;
        unmeasuredColours(d);
      } else {
        o.material = view.plainMaterial(d.side); o.geometry = d.geometry;
      }
    }
    for (const line of part.edges) line.visible = state.edges;
    for (const [i, o] of part.nodes) o.visible = !part.hidden.has(i);
    for (const s of part.lodSets) {
      const hidden = part.hidden.has(s.node);
      s.base.visible = !hidden && state.lod === 0;
      s.levels.forEach((o, k) => { o.visible = !hidden && state.lod === k + 1; });
    }
    updatePanel();
    render();
  }

  function unmeasuredColours(d) {
    const g = d.geometry;
    if (g.attributes.color) return;
    const T = P.THREE, l = srgb(C.unmeasured), n = g.attributes.position.count;
    const rgb = new Float32Array(3 * n);
    for (let i = 0; i < n; i++) { rgb[3 * i] = l.r; rgb[3 * i + 1] = l.g; rgb[3 * i + 2] = l.b; }
    g.setAttribute('color', new T.BufferAttribute(rgb, 3));
  }

  function fitCamera() {
    const T = P.THREE, { camera, controls } = view;
    const box = new T.Box3().setFromObject(part.gltf.scene);
    if (box.isEmpty()) throw new Error(`${part.info.name}: nothing to draw (empty bounds)`);
    const sphere = box.getBoundingSphere(new T.Sphere());
    const r = Math.max(sphere.radius, 1e-6);
    part.sphere = sphere;
    camera.near = r / 100; camera.far = r * 100;
    camera.updateProjectionMatrix();
    // The bounding sphere fits the smaller field of view, from above and to the side so
    // that the top and two sides are lit differently.
    const half = T.MathUtils.degToRad(camera.fov / 2);
    const fit = Math.min(half, Math.atan(Math.tan(half) * camera.aspect));
    const dist = (r / Math.sin(fit)) * 1.05;
    const dir = new T.Vector3(1.0, 0.8, 1.3).normalize();
    camera.position.copy(sphere.center).addScaledVector(dir, dist);
    controls.target.copy(sphere.center);
    controls.minDistance = r / 1000; controls.maxDistance = r * 20;
    controls.update();
  }

  // ------------------------------------------------------------------ the worst triangle

  function worstTriangle() {
    let best = null;
    for (const [meshIndex, ins] of part.byMesh) {
      let t = -1, v = -Infinity;
      for (let i = 0; i < ins.dev.length; i++) if (ins.dev[i] > v) { v = ins.dev[i]; t = i; }
      if (t < 0) continue;
      const rel = v / ins.tol;
      if (best && rel <= best.rel) continue;
      let p = 0;
      while (ins.offs[p + 1] <= t) p++;
      const d = part.meshes.find((x) => x.mesh === meshIndex && x.primitive === p && x.lod === 0
                                        && isShown(x.object));
      if (d) best = { d, local: t - ins.offs[p], rel, dev: v, tol: ins.tol, mesh: meshIndex };
    }
    return best;
  }

  function isShown(o) {
    for (let x = o; x; x = x.parent) if (!x.visible) return false;
    return true;
  }

  async function showWorst() {
    if (!part) throw new Error('no part open');
    const w = worstTriangle();
    if (!w) throw new Error(part.inspectProblem || 'no measured triangle to show');
    const T = P.THREE, { camera, controls } = view;
    const o = w.d.object, g = w.d.geometry, idx = g.index ? g.index.array : null;
    o.updateWorldMatrix(true, false);
    const v = [0, 1, 2].map((k) => new T.Vector3().fromBufferAttribute(
      g.attributes.position, idx ? idx[3 * w.local + k] : 3 * w.local + k).applyMatrix4(o.matrixWorld));
    const c = v[0].clone().add(v[1]).add(v[2]).multiplyScalar(1 / 3);
    const n = new T.Vector3().subVectors(v[1], v[0]).cross(new T.Vector3().subVectors(v[2], v[0])).normalize();
    const size = Math.max(v[0].distanceTo(v[1]), v[1].distanceTo(v[2]), v[2].distanceTo(v[0]), 1e-6);
    const r = part.sphere.radius;
    // Close enough that the triangle spans about a sixth of the view's height.
    const dist = Math.min(Math.max(size * 6 / (2 * Math.tan(T.MathUtils.degToRad(camera.fov / 2))), r / 200), 2 * r);
    const away = c.clone().sub(part.sphere.center).normalize();
    const candidates = [n, n.clone().negate(), away];
    for (const s of [-1, 1]) for (const a of [[1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [1, -1, 1], [-1, 1, 1], [1, 1, -1]]) {
      candidates.push(new T.Vector3(...a).normalize().multiplyScalar(s));
    }
    const ray = new T.Raycaster();
    const targets = part.meshes.filter((x) => isShown(x.object)).map((x) => x.object);
    let chosen = null;
    for (const dir of candidates) {
      if (!(dir.lengthSq() > 0.5)) continue;
      const from = c.clone().addScaledVector(dir, dist);
      ray.set(from, dir.clone().negate());
      ray.near = 0; ray.far = dist * 2;
      const hit = ray.intersectObjects(targets, false)[0];
      // Seen when the first surface along the line of sight is the triangle itself.
      if (hit && hit.object === o && hit.faceIndex === w.local) { chosen = dir; break; }
    }
    const dir = chosen || n;
    camera.near = Math.min(r / 100, dist / 20);
    camera.updateProjectionMatrix();
    camera.position.copy(c).addScaledVector(dir, dist);
    controls.target.copy(c);
    controls.update();
    setStatus(`worst triangle: ${w.dev.toFixed(4)} mm of ${w.tol} mm (${(100 * w.rel).toFixed(0)} %)`
              + (chosen ? '' : '; hidden from every side tried'));
    render();
    return { deviation_mm: w.dev, tolerance_mm: w.tol, visible: !!chosen, mesh: w.mesh };
  }

  function project(pMm) {
    if (!part) throw new Error('no part open');
    const T = P.THREE;
    const v = new T.Vector3(pMm[0] * MM, pMm[1] * MM, pMm[2] * MM);
    if ((DATA.up_axis || 'z') === 'z') v.set(v.x, v.z, -v.y); // prep's Z-up -> glTF's Y-up turn
    part.gltf.scene.updateWorldMatrix(true, false);
    v.applyMatrix4(part.gltf.scene.matrixWorld).project(view.camera);
    const box = el('view-canvas').getBoundingClientRect();
    return [(v.x + 1) / 2 * box.width, (1 - v.y) / 2 * box.height];
  }

  // ------------------------------------------------------------------ the panel

  function setStatus(text, isError) {
    const s = el('view-status');
    if (!s) return;
    s.textContent = text;
    s.classList.toggle('error', !!isError);
  }

  function fmt(x, d) { return typeof x === 'number' && Number.isFinite(x) ? x.toFixed(d) : '-'; }

  function updatePanel() {
    const has = !!part;
    el('view-title').textContent = has ? part.info.name : 'no part open';
    for (const b of document.querySelectorAll('input[name="view-overlay"]')) {
      b.checked = b.value === state.overlay;
      b.disabled = !has;
    }
    el('view-edges').checked = state.edges;
    el('view-edges').disabled = !has || !part.edges.length;
    const lod = el('view-lod');
    if (has && lod.options.length !== part.levels + 1) {
      lod.replaceChildren(...Array.from({ length: part.levels + 1 }, (_, k) => new Option(
        k ? `level ${k} (MSFT_lod)` : 'full resolution', String(k))));
    }
    lod.value = String(state.lod);
    lod.disabled = !has || part.levels === 0;
    el('view-worst').disabled = !has || !part.byMesh.size;
    el('view-reset').disabled = !has;
    const legend = el('view-legend');
    legend.hidden = !(has && state.overlay === 'deviation');
    if (has) {
      const tols = [...new Set([...part.byMesh.values()].map((x) => x.tol))];
      const one = tols.length === 1 ? tols[0] : null;
      el('legend-lo').textContent = '0 mm';
      el('legend-mid').textContent = one !== null ? `${+(one / 2).toPrecision(3)} mm` : '0.5 x';
      el('legend-hi').textContent = one !== null ? `${one} mm (tolerance)` : '1 x each mesh\'s tolerance';
      let open = 0, nm = 0;
      for (const x of part.byMesh.values()) { open += x.open.length / 6; nm += x.nonManifold.length / 6; }
      el('legend-open').textContent = `open edges (${open})`;
      el('legend-nm').textContent = `non-manifold edges (${nm})`;
      const note = el('view-note');
      note.textContent = part.inspectProblem ? `No deviation data: ${part.inspectProblem}`
        : (state.lod > 0 && state.overlay === 'deviation' ? 'Deviations are measured on the full-resolution mesh.' : '');
    }
  }

  function buildTree() {
    const tree = el('view-tree');
    const json = part.json;
    const names = new Map(part.info.meshes.map((m) => [m.name, m]));
    const item = (i, depth) => {
      const def = json.nodes[i];
      const li = document.createElement('li');
      const label = document.createElement('label');
      const box = document.createElement('input');
      box.type = 'checkbox'; box.checked = true; box.dataset.node = String(i);
      box.addEventListener('change', () => {
        if (box.checked) part.hidden.delete(i); else part.hidden.add(i);
        applyState();
      });
      const mesh = def.mesh !== undefined ? json.meshes[def.mesh] : null;
      let text = def.name || (mesh && mesh.name) || `node ${i}`;
      const rec = mesh ? names.get(mesh.name) : null;
      if (rec) text += ` — max ${fmt(rec.max_deviation_mm, 3)} / ${rec.tolerance_mm} mm`;
      label.append(box, ' ', text);
      li.appendChild(label);
      const kids = (def.children || []).filter((k) => part.nodes.has(k));
      if (kids.length && depth < 64) {
        const ul = document.createElement('ul');
        for (const k of kids) ul.appendChild(item(k, depth + 1));
        li.appendChild(ul);
      }
      return li;
    };
    const ul = document.createElement('ul');
    const scene = json.scenes?.[json.scene ?? 0];
    for (const i of scene?.nodes || []) if (part.nodes.has(i)) ul.appendChild(item(i, 0));
    tree.replaceChildren(ul);
  }

  // ------------------------------------------------------------------ the API

  async function open(key) {
    const info = DATA.parts[key];
    if (!info) throw new Error(`no 3D data for ${key} in this report`);
    const mine = ++token;
    setStatus(`loading ${info.name} ...`);
    el('view').classList.add('open');
    await ensureThree();
    initView();
    window.PREP_PARTS = window.PREP_PARTS || {};
    if (!window.PREP_PARTS[key]) await loadScript(info.script);
    const blob = window.PREP_PARTS[key];
    if (!blob) throw new Error(`${info.script} did not define the data of ${key}`);
    const built = await buildPart(key, info, blob);
    // The base64 copy is not needed once parsed; opening the part again reloads it.
    delete window.PREP_PARTS[key];
    if (mine !== token) {
      built.root.traverse((o) => o.geometry?.dispose?.());
      return null;
    }
    disposePart();
    part = built;
    view.scene.add(part.root);
    state.lod = 0;
    fitCamera();
    buildTree();
    applyState();
    for (const b of document.querySelectorAll('button.view')) b.classList.toggle('current', b.dataset.part === key);
    const tris = part.meshes.filter((d) => d.lod === 0).reduce((n, d) => n + (d.geometry.index ? d.geometry.index.count : d.geometry.attributes.position.count) / 3, 0);
    setStatus(part.inspectProblem ? `no deviation data: ${part.inspectProblem}`
      : `${part.nodes.size} nodes, ${tris.toLocaleString('en')} triangles drawn`);
    return summary();
  }

  function summary() {
    return part && {
      key: part.key, meshes: part.meshes.length, edges: part.edges.length, levels: part.levels,
      measured_meshes: part.byMesh.size, inspect_problem: part.inspectProblem, overlay: state.overlay,
    };
  }

  function setOverlay(mode) {
    if (!['materials', 'plain', 'deviation'].includes(mode)) throw new Error(`unknown overlay ${mode}`);
    state.overlay = mode;
    applyState();
    return summary();
  }

  function setEdges(on) { state.edges = !!on; applyState(); return summary(); }

  function setLod(level) {
    const k = Number(level);
    if (!part || !(k >= 0 && k <= part.levels)) throw new Error(`no level ${level}`);
    state.lod = k;
    applyState();
    return summary();
  }

  function resetView() { if (part) { fitCamera(); render(); } }

  // UI actions show their failures in the panel; the API's promises reject with them.
  function ui(fn) {
    return (...args) => Promise.resolve().then(() => fn(...args)).catch((e) => {
      setStatus(String(e && e.message ? e.message : e), true);
      console.error(e);
    });
  }

  function wire() {
    for (const b of document.querySelectorAll('button.view')) {
      b.addEventListener('click', ui(() => {
        el('view').scrollIntoView({ block: 'nearest' });
        return open(b.dataset.part);
      }));
    }
    for (const b of document.querySelectorAll('input[name="view-overlay"]')) {
      b.addEventListener('change', ui(() => setOverlay(b.value)));
    }
    el('view-edges').addEventListener('change', ui(() => setEdges(el('view-edges').checked)));
    el('view-lod').addEventListener('change', ui(() => setLod(el('view-lod').value)));
    el('view-worst').addEventListener('click', ui(showWorst));
    el('view-reset').addEventListener('click', ui(resetView));
    updatePanel();
  }

  if (DATA.bundle) wire();
  window.prepViewer = { open, setOverlay, setEdges, setLod, showWorst, project, resetView, summary, ready: !!DATA.bundle };
})();

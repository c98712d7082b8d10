// esbuild entry of the three.js bundle report.html's 3D view loads (prep/report/bundle.py).
//
// In:  three.js and its addons from the pinned npm tools (.tools/node_modules/three).
// Out: one classic script that sets window.PREP_THREE; a classic script because Chromium
//      and Firefox refuse ES-module imports (and fetch) from file:// pages, where a
//      report.html opened from disk lives. MeshoptDecoder (its WASM inlined as base64, so
//      nothing is fetched) lets GLTFLoader read EXT_meshopt_compression (--compress meshopt).

/*! MeshoptDecoder: part of the meshoptimizer library, distributed under the terms of the MIT
 *  License; Copyright (C) 2016-2026, by Arseny Kapoulkine (arseny.kapoulkine@gmail.com).
 *  (Its own header is a plain comment, which esbuild would drop; this one is kept.) */

import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { MeshoptDecoder } from 'three/addons/libs/meshopt_decoder.module.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { RoomEnvironment } from 'three/addons/environments/RoomEnvironment.js';
import { LineSegments2 } from 'three/addons/lines/LineSegments2.js';
import { LineSegmentsGeometry } from 'three/addons/lines/LineSegmentsGeometry.js';
import { LineMaterial } from 'three/addons/lines/LineMaterial.js';

window.PREP_THREE = {
  THREE, GLTFLoader, MeshoptDecoder, OrbitControls, RoomEnvironment, LineSegments2, LineSegmentsGeometry, LineMaterial,
};

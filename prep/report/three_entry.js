// esbuild entry of the three.js bundle report.html's 3D view loads (prep/report/bundle.py).
//
// In:  three.js and its addons from the pinned npm tools (.tools/node_modules/three).
// Out: one classic script that sets window.PREP_THREE; a classic script because Chromium
//      and Firefox refuse ES-module imports (and fetch) from file:// pages, where a
//      report.html opened from disk lives.

import * as THREE from 'three';
import { GLTFLoader } from 'three/addons/loaders/GLTFLoader.js';
import { OrbitControls } from 'three/addons/controls/OrbitControls.js';
import { RoomEnvironment } from 'three/addons/environments/RoomEnvironment.js';
import { LineSegments2 } from 'three/addons/lines/LineSegments2.js';
import { LineSegmentsGeometry } from 'three/addons/lines/LineSegmentsGeometry.js';
import { LineMaterial } from 'three/addons/lines/LineMaterial.js';

window.PREP_THREE = {
  THREE, GLTFLoader, OrbitControls, RoomEnvironment, LineSegments2, LineSegmentsGeometry, LineMaterial,
};

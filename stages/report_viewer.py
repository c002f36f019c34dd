"""The report's interactive 3D viewer: the final mesh (and the others of the report) in three.js, offline.

``write_viewer`` copies the pinned three.js (classic scripts, put in place by ``scripts/fetch-three.sh``) into
``out_dir/viewer/``, writes the meshes (decimated; coloured by their SDF's colour network where one is given) as
base64 typed arrays into ``viewer/meshes.js`` and the viewer code into ``viewer/viewer.js``, all loaded by classic
``<script src>`` tags: a ``file://`` page may run those, while browsers block its ``fetch()`` / XHR and ES-module
imports of other ``file://`` URLs. Without three.js the report still writes and its viewer section says why it is
missing (one warning).
"""
from __future__ import annotations

import base64
import html
import json
import math
import os
import shutil
import sys
from pathlib import Path
from typing import Optional
import numpy as np
import trimesh

from stages import logger
from stages.export.mesh import decimate, vertex_colors, with_colors
from stages.scene.model import View
from stages.sdf.model import load_model

THREE_DIR_ENV = "SURFACESPLAT_THREE_DIR"  # overrides where three.js is looked for
THREE_FILES = ("three.min.js", "OrbitControls.js", "LICENSE")  # what scripts/fetch-three.sh keeps, copied as they are
FINAL_FACES = 50_000  # the final mesh is decimated to about this many faces in the viewer
OTHER_FACES = 20_000  # every other mesh of the viewer to about this many
CANVAS = (760, 520)  # width, height of the viewer in CSS pixels

VIEWER_JS = r"""
(function () {
  "use strict";
  var box = document.getElementById("viewer");
  var data = window.SURFACESPLAT_MESHES;
  function fail(text) { box.innerHTML = ""; box.className = "viewer-off"; box.textContent = text; }
  if (!window.THREE || !THREE.OrbitControls || !data) {
    fail("3D viewer unavailable: its scripts did not load");
    return;
  }
  function bytes(b64) {
    var s = atob(b64), out = new Uint8Array(s.length);
    for (var i = 0; i < s.length; i++) out[i] = s.charCodeAt(i);
    return out.buffer;
  }
  var renderer;
  try {
    renderer = new THREE.WebGLRenderer({antialias: true, preserveDrawingBuffer: true});
  } catch (e) { fail("3D viewer unavailable: this browser has no WebGL (" + e.message + ")"); return; }
  var canvas = box.querySelector(".viewer-canvas");
  var width = canvas.clientWidth, height = canvas.clientHeight;
  renderer.setPixelRatio(window.devicePixelRatio || 1);
  renderer.setSize(width, height);
  renderer.setClearColor(0xffffff, 1);
  canvas.appendChild(renderer.domElement);
  var scene = new THREE.Scene();
  var view = data.view;
  var camera = new THREE.PerspectiveCamera(view.fov, width / height, view.radius / 100, view.radius * 100);
  camera.up.fromArray(view.up);
  camera.position.fromArray(view.eye);
  scene.add(new THREE.HemisphereLight(0xffffff, 0x606878, 0.5));
  var light = new THREE.DirectionalLight(0xffffff, 0.6);
  light.position.set(0.3, 0.6, 1.0);  // from above right of the viewer: follows the camera
  camera.add(light);
  scene.add(camera);
  var controls = new THREE.OrbitControls(camera, renderer.domElement);
  controls.target.fromArray(view.target);
  controls.update();
  controls.saveState();
  var meshes = data.meshes.map(function (m) {
    var g = new THREE.BufferGeometry();
    g.setAttribute("position", new THREE.BufferAttribute(new Float32Array(bytes(m.positions)), 3));
    g.setAttribute("normal", new THREE.BufferAttribute(new Int8Array(bytes(m.normals)), 3, true));
    if (m.colors) g.setAttribute("color", new THREE.BufferAttribute(new Uint8Array(bytes(m.colors)), 3, true));
    var index = m.index_bytes === 2 ? new Uint16Array(bytes(m.index)) : new Uint32Array(bytes(m.index));
    g.setIndex(new THREE.BufferAttribute(index, 1));
    var mat = new THREE.MeshStandardMaterial({color: m.colors ? 0xffffff : 0xb8c2dc, vertexColors: !!m.colors,
                                              roughness: 1.0, metalness: 0.0, side: THREE.DoubleSide});
    return new THREE.Mesh(g, mat);
  });
  var select = document.getElementById("viewer-mesh"), wire = document.getElementById("viewer-wire");
  function render() { renderer.render(scene, camera); }
  function show() {
    meshes.forEach(function (mesh, i) { mesh.visible = i === +select.value; mesh.material.wireframe = wire.checked; });
    render();
  }
  meshes.forEach(function (mesh) { scene.add(mesh); });
  select.addEventListener("change", show);
  wire.addEventListener("change", show);
  document.getElementById("viewer-reset").addEventListener("click", function () { controls.reset(); render(); });
  controls.addEventListener("change", render);
  show();
  var r = renderer.domElement.getBoundingClientRect();  // where it drew, in page pixels (read by the tests)
  box.setAttribute("data-drawn", [r.left + window.scrollX, r.top + window.scrollY, r.width, r.height].join(","));
}());
"""


def three_dir() -> Path:
    """Where ``scripts/fetch-three.sh`` puts three.js: ``$SURFACESPLAT_THREE_DIR``, else
    ``<interpreter prefix>/share/surfacesplat/three`` (the ``.venv`` of bootstrap)."""
    return Path(os.environ.get(THREE_DIR_ENV) or Path(sys.prefix) / "share" / "surfacesplat" / "three")


def b64(a: np.ndarray) -> str:
    """Base64 of an array's bytes (little-endian, as JavaScript typed arrays read them on every common machine)."""
    return base64.b64encode(np.ascontiguousarray(a).tobytes()).decode("ascii")


def viewer_mesh(mesh: trimesh.Trimesh, max_faces: int, sdf: Optional[Path]) -> trimesh.Trimesh:
    """``mesh`` decimated to about ``max_faces`` and, given an ``sdf.h5`` (``color.pt`` beside it), coloured by
    that SDF's colour network (head-on colour, as ``export`` does); else with its own colours, if any."""
    small = decimate(mesh, max_faces)
    if sdf is None:
        return small
    try:
        model = load_model(Path(sdf), Path(sdf).with_name("color.pt"))
    except Exception as e:  # missing, truncated or foreign files raise many types (h5py, torch)
        logger.warning("report: viewer mesh not coloured: cannot load %s (%s)", sdf, e)
        return small
    return with_colors(small, vertex_colors(model, np.asarray(small.vertices)))


def mesh_record(label: str, mesh: trimesh.Trimesh) -> dict:
    """The viewer's JSON of one mesh: base64 float32 positions, int8 normals, uint8 RGB vertex colours (None when
    the mesh has none) and uint16/uint32 triangle indices."""
    normals = np.round(np.clip(mesh.vertex_normals, -1, 1) * 127).astype(np.int8)  # [V, 3]
    colors = None
    if mesh.visual.kind == "vertex":
        colors = b64(np.asarray(mesh.visual.vertex_colors)[:, :3].astype(np.uint8))  # [V, 3]
    index_type = np.uint16 if len(mesh.vertices) < 2**16 else np.uint32
    return {
        "label": label,
        "positions": b64(np.asarray(mesh.vertices, np.float32)),  # [V, 3]
        "normals": b64(normals),
        "colors": colors,
        "index": b64(np.asarray(mesh.faces).astype(index_type)),  # [F, 3]
        "index_bytes": np.dtype(index_type).itemsize,
        "n_vertices": len(mesh.vertices),
        "n_faces": len(mesh.faces),
    }


def view_record(camera: View, center: np.ndarray, radius: float) -> dict:
    """The viewer's start: eye, target, up and vertical field of view (degrees) of an OpenCV ``camera`` looking at
    ``center`` [3]; ``radius`` (of the objects' bounding sphere) sets the clipping planes."""
    return {
        "eye": camera.c2w[:3, 3].tolist(),
        "target": np.asarray(center, float).tolist(),
        "up": (-camera.c2w[:3, 1]).tolist(),
        "fov": math.degrees(2 * math.atan(0.5 * camera.height / camera.K[1, 1])),
        "radius": float(radius),
    }


def write_viewer(
    meshes: list[tuple[str, trimesh.Trimesh, Optional[Path]]],
    camera: View,
    center: np.ndarray,
    radius: float,
    out_dir: Path,
) -> tuple[str, bool]:
    """Write ``out_dir/viewer/`` and return the HTML of the viewer section.

    Args:
        meshes: (label, mesh, sdf.h5 that colours it or None), the final mesh first (shown at start, with the
            most faces).
        camera: the start view (an OpenCV camera looking at ``center``).
        center: [3] centre of the objects' bounding sphere, the point the view orbits.
        radius: radius of that sphere.
        out_dir: the report folder.

    Returns:
        The section's HTML (the canvas and its controls, or a note saying why there is no viewer), and whether the
        viewer was written.
    """
    source = three_dir()
    absent = [name for name in THREE_FILES if not (source / name).is_file()]
    if absent:
        logger.warning("report: no 3D viewer: three.js not found in %s (run scripts/fetch-three.sh)", source)
        return ('<p class="note">3D viewer unavailable: three.js is not installed '
                "(<code>scripts/fetch-three.sh</code> puts it in place)</p>", False)  # fmt: skip
    folder = Path(out_dir) / "viewer"
    folder.mkdir(parents=True, exist_ok=True)
    for name in THREE_FILES:
        shutil.copyfile(source / name, folder / name)
    records = [mesh_record(label, viewer_mesh(mesh, FINAL_FACES if k == 0 else OTHER_FACES, sdf))
               for k, (label, mesh, sdf) in enumerate(meshes)]  # fmt: skip
    data = {"view": view_record(camera, center, radius), "meshes": records}
    (folder / "meshes.js").write_text(f"window.SURFACESPLAT_MESHES = {json.dumps(data)};\n", encoding="utf-8")
    (folder / "viewer.js").write_text(VIEWER_JS.lstrip(), encoding="utf-8")
    version = (source / "VERSION").read_text().strip() if (source / "VERSION").is_file() else "?"
    options = "".join(f"<option value='{k}'>{html.escape(r['label'])} ({r['n_faces']:,} faces)</option>"
                      for k, r in enumerate(records))  # fmt: skip
    width, height = CANVAS
    scripts = "".join(f'<script src="viewer/{name}"></script>'
                      for name in ("three.min.js", "OrbitControls.js", "meshes.js", "viewer.js"))  # fmt: skip
    return (
        f'<div id="viewer" class="viewer" style="width:{width}px">'
        f'<div class="viewer-canvas" style="width:{width}px;height:{height}px"></div>'
        f'<div class="viewer-bar"><select id="viewer-mesh">{options}</select> '
        '<label><input type="checkbox" id="viewer-wire"> wireframe</label> '
        '<button type="button" id="viewer-reset">reset view</button> '
        "<span class='meta'>drag: rotate, right-drag: pan, wheel: zoom; normalised frame; "
        f"three.js {html.escape(version)}</span></div></div>{scripts}",
        True,
    )

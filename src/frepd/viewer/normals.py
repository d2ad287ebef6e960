"""Exact field normals in the browser.

viser 1.1.1 has no mesh message that carries normals: its client recomputes vertex normals
from the triangles for every mesh it draws (``computeVertexNormals`` in its BasicMesh, GLB,
skinned and batched mesh components, a GLB's own NORMAL attribute included). So the viewer
sends each surface's exact normals as the positions of a hidden float32 point cloud named
:func:`normals_node` (binary, updated in place like the vertices, in the same atomic batch),
and :data:`EXACT_NORMALS_JS`, run once in every client, copies them into the surface mesh's
``normal`` attribute: it replaces that geometry's ``computeVertexNormals`` with the copy and
copies again before each render in which either array changed (a three.js ``Scene``
``onBeforeRender``, which runs before any attribute upload of the frame; it also hooks a
surface mounted since the last frame, after a level change, before that surface is drawn).

The script finds viser's scene nodes the only way its client offers: the ``mutable`` object of
its React viewer context (``nodeRefFromName``: node name -> three.js object), reached from the
page's React root. Were a viser update to change that, the browser would fall back to its own
normals; ``tests/test_viewer.py`` reads the normals the browser draws with and fails then."""

from __future__ import annotations

SURFACE_PREFIX = "/surface/"
NORMALS_PREFIX = "/surface_normals/"


def surface_node(index: int) -> str:
    """viser node name of object ``index``'s surface mesh."""
    return f"{SURFACE_PREFIX}{index}"


def normals_node(index: int) -> str:
    """viser node name of the hidden point cloud that carries that surface's normals."""
    return f"{NORMALS_PREFIX}{index}"


# window.frepdViewerNodes() returns viser's node table (name -> three.js object), or null before
# the page has mounted; scripts and tests use it to look at what the browser draws.
EXACT_NORMALS_JS = """
(() => {
  if (window.frepdViewerNodes) return;
  const NORMALS = "@NORMALS@", SURFACE = "@SURFACE@";
  let viewer = null;  // viser's ViewerMutable
  window.frepdViewerNodes = () => {
    if (viewer) return viewer.nodeRefFromName;
    const root = document.getElementById("root");
    const key = root && Object.keys(root).find((k) => k.startsWith("__reactContainer$"));
    const stack = key ? [root[key]] : [];
    for (let visited = 0; stack.length && visited < 200000; visited++) {
      const fiber = stack.pop();
      const value = fiber.memoizedProps && fiber.memoizedProps.value;
      const mutable = value && value.mutable && value.mutable.current;
      if (mutable && mutable.nodeRefFromName) {
        viewer = mutable;
        return mutable.nodeRefFromName;
      }
      if (fiber.sibling) stack.push(fiber.sibling);
      if (fiber.child) stack.push(fiber.child);
    }
    return null;
  };
  const first = (node, test) => {
    let found = null;
    node.traverse((o) => { if (!found && test(o)) found = o; });
    return found;
  };
  const copiers = new Set();
  const hooked = new WeakSet();
  const hookScene = (object) => {
    while (object.parent) object = object.parent;
    if (!object.isScene || hooked.has(object)) return;
    hooked.add(object);
    const previous = object.onBeforeRender;
    object.onBeforeRender = function (...args) {
      scan();  // a surface mounted since the last frame is hooked before it is first drawn
      for (const copy of copiers) copy(false);
      return previous.apply(this, args);
    };
  };
  const install = (mesh, points) => {
    const geometry = mesh.geometry;
    let last = [];
    const copy = (always) => {
      const source = points.geometry.getAttribute("position");
      const position = geometry.getAttribute("position");
      if (!source || !position || source.count !== position.count) return false;
      let normal = geometry.getAttribute("normal");
      const state = [source, source.version, position, position.version, normal];
      if (!always && state.every((v, i) => v === last[i])) return true;
      if (!normal || normal.count !== position.count) {
        normal = new position.constructor(new Float32Array(3 * position.count), 3);
        geometry.setAttribute("normal", normal);
      }
      normal.array.set(source.array);
      normal.needsUpdate = true;
      last = [source, source.version, position, position.version, normal];
      return true;
    };
    // three.js's own, kept once per geometry (a geometry is hooked again when its normals node is new)
    geometry.frepdComputed = geometry.frepdComputed || geometry.computeVertexNormals.bind(geometry);
    // a mesh update whose normals are not there yet (the point cloud syncs after the mesh, in the same
    // React commit): three.js's normals for now, and the copy once the commit is done
    geometry.computeVertexNormals = () => {
      if (copy(true)) return;
      geometry.frepdComputed();
      queueMicrotask(() => copy(true));
    };
    const copier = (always) => {
      if (!mesh.parent) copiers.delete(copier);  // the mesh was removed (a level change)
      else copy(always);
    };
    copiers.add(copier);
    copy(true);
    hookScene(mesh);
  };
  const scan = () => {
    const nodes = window.frepdViewerNodes();
    if (!nodes) return;
    for (const name of Object.keys(nodes)) {
      if (!name.startsWith(NORMALS) || !nodes[name]) continue;
      const surface = nodes[SURFACE + name.slice(NORMALS.length)];
      if (!surface || !surface.parent || !nodes[name].parent) continue;  // removed (the table keeps the last)
      const mesh = first(surface, (o) => o.isMesh);
      const points = first(nodes[name], (o) => o.isPoints);
      if (!mesh || !points || (mesh.frepdNormals === points && mesh.frepdGeometry === mesh.geometry)) continue;
      mesh.frepdNormals = points;
      mesh.frepdGeometry = mesh.geometry;
      install(mesh, points);
      if (viewer.requestRender) viewer.requestRender();
    }
  };
  // until the first surface has hooked the scene (then every render scans first)
  const tick = () => { scan(); if (!copiers.size) setTimeout(tick, 50); };
  tick();
})();
""".replace("@NORMALS@", NORMALS_PREFIX).replace("@SURFACE@", SURFACE_PREFIX)

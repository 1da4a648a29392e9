#!/usr/bin/env python3
"""Embree peer benchmark: casts the Rust depth renderer's camera rays against the same scene with
Intel Embree (through Open3D's ``RaycastingScene`` or through ``embreex``) and reports Embree's ray
rate and its per-ray hit parameters.

Usage:
    python3 bench/embree_peer.py --dir DIR [--reps 5] [--threads 1] [--backend auto|open3d|embreex]

The files in DIR (written by the Rust side; the contract)
---------------------------------------------------------
* ``meta.json``: ``{"triangles": T, "rays": R, "width": W, "height": H}`` with ``R = W * H``.
* ``triangles.f32``: little-endian float32, ``T * 9`` values; triangle k is 3 vertices (x, y, z),
  world coordinates in metres.
* ``rays.f32``: little-endian float32, ``R * 6`` values; per ray the origin (x, y, z) then the
  direction (dx, dy, dz). Directions are NOT normalised (their camera-frame z component is 1), so the
  hit parameter t equals the z-depth. t is returned in units of the given direction (hit point =
  origin + t * direction), as Embree and Open3D do natively.

What it does
------------
1. Loads and validates the files (sizes against ``meta.json``, finite values). A missing or malformed
   file: a message naming the file on stderr, exit status 2.
2. Builds the scene with the backend: ``--backend auto`` (default) tries Open3D first, then embreex.
   * open3d: one ``add_triangles`` call with a flat (T*3, 3) vertex tensor and indices
     ``arange(T*3).reshape(T, 3)``; rays are cast with ``cast_rays(rays, nthreads=threads)``.
   * embreex: one ``TriangleMesh`` of (T, 3, 3) float32 triangles; ``scene.run(o, d, output=1)``.
     embreex is single-threaded (it loops over ``rtcIntersect1``), so ``threads`` is reported as 1
     whatever was asked. Its distance convention is probed once on a tiny scene: if it returned
     Euclidean distances, directions would be normalised and t converted back as distance / |d|
     (embreex 4.4 returns the parametric tfar, so this path is normally unused).
   If no backend imports, prints ``{"available": false, "reason": "..."}`` and exits 0.
3. Build time (``build_seconds``): scene creation, adding the mesh and the BVH commit (both
   backends commit lazily, so one ray is cast to force it). Not included in the ray timings.
   Then ``--reps`` repetitions of casting all R rays (closest hit) are timed with
   ``time.perf_counter``; only the cast call is inside the timer (the ray arrays are prepared
   before). Reported: the best and the median repetition.
4. Writes ``DIR/t_hit.f32``: R little-endian float32 values, t of each ray, ``inf`` for a miss.
5. Prints one JSON line on stdout::

    {"available": true, "backend": "open3d" | "embreex", "version": "...", "threads": N,
     "rays": R, "triangles": T, "hits": <number of finite t>, "build_seconds": ...,
     "best_seconds": ..., "median_seconds": ..., "rays_per_s": R / best_seconds,
     "rays_per_s_per_core": rays_per_s / threads}

Requirements: Python 3.11, numpy, and ``open3d`` (pip; on Debian its wheel needs the apt package
``libusb-1.0-0`` to import) and/or ``embreex`` (pip).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time

import numpy as np

# embreex reports a miss as the initial tfar (1e37) with geomID -1; anything this large is a miss.
_EMBREEX_MISS = 1e30


class InputError(Exception):
    """A missing or malformed input file (exit status 2)."""


def _load_f32(path: str, count: int) -> np.ndarray:
    if not os.path.isfile(path):
        raise InputError(f"{path}: missing")
    size = os.path.getsize(path)
    if size != count * 4:
        raise InputError(f"{path}: {size} bytes, expected {count * 4} ({count} float32 values)")
    data = np.fromfile(path, dtype="<f4")
    if data.size != count:
        raise InputError(f"{path}: read {data.size} float32 values, expected {count}")
    if not np.all(np.isfinite(data)):
        raise InputError(f"{path}: contains non-finite values")
    return data.astype(np.float32, copy=False)


def load_inputs(d: str) -> tuple[dict, np.ndarray, np.ndarray]:
    """Returns (meta, triangles (T, 3, 3) float32, rays (R, 6) float32)."""
    meta_path = os.path.join(d, "meta.json")
    if not os.path.isfile(meta_path):
        raise InputError(f"{meta_path}: missing")
    try:
        with open(meta_path, encoding="utf-8") as f:
            meta = json.load(f)
    except (OSError, ValueError) as e:
        raise InputError(f"{meta_path}: cannot parse JSON ({e})") from e
    if not isinstance(meta, dict):
        raise InputError(f"{meta_path}: expected a JSON object")
    for key in ("triangles", "rays", "width", "height"):
        v = meta.get(key)
        if not isinstance(v, int) or isinstance(v, bool) or v < 0:
            raise InputError(f"{meta_path}: '{key}' must be a non-negative integer, got {v!r}")
    t, r = meta["triangles"], meta["rays"]
    if r != meta["width"] * meta["height"]:
        raise InputError(f"{meta_path}: rays = {r} but width * height = {meta['width'] * meta['height']}")
    if t == 0:
        raise InputError(f"{meta_path}: 'triangles' is 0 (nothing to cast against)")
    if r == 0:
        raise InputError(f"{meta_path}: 'rays' is 0 (nothing to cast)")
    tris = _load_f32(os.path.join(d, "triangles.f32"), t * 9).reshape(t, 3, 3)
    rays = _load_f32(os.path.join(d, "rays.f32"), r * 6).reshape(r, 6)
    return meta, tris, rays


# ---------------------------------------------------------------------------------------- backends


class Open3DBackend:
    name = "open3d"

    def __init__(self, threads: int):
        import open3d  # noqa: F401  (ImportError propagates to the caller)
        import open3d.core as o3c

        self.o3d = open3d
        self.o3c = o3c
        self.version = open3d.__version__
        self.threads = threads

    def build(self, tris: np.ndarray) -> None:
        o3c = self.o3c
        t = tris.shape[0]
        verts = np.ascontiguousarray(tris.reshape(t * 3, 3), dtype=np.float32)
        idx = np.arange(t * 3, dtype=np.uint32).reshape(t, 3)
        self.scene = self.o3d.t.geometry.RaycastingScene(nthreads=self.threads)
        self.scene.add_triangles(o3c.Tensor(verts), o3c.Tensor(idx))
        # The BVH is committed lazily on the first query: force it here so it is timed as build.
        probe = np.array([[verts[0, 0], verts[0, 1], verts[0, 2] + 1.0, 0.0, 0.0, -1.0]], np.float32)
        self.scene.cast_rays(o3c.Tensor(probe), nthreads=self.threads)

    def prepare(self, rays: np.ndarray) -> None:
        self.rays_t = self.o3c.Tensor(np.ascontiguousarray(rays, dtype=np.float32))

    def cast(self):
        return self.scene.cast_rays(self.rays_t, nthreads=self.threads)

    def t_hit(self, result) -> np.ndarray:
        return result["t_hit"].numpy().astype(np.float32, copy=False).reshape(-1)


class EmbreexBackend:
    name = "embreex"

    def __init__(self, threads: int):
        import embreex
        from embreex import mesh_construction, rtcore_scene

        self.rtcore_scene = rtcore_scene
        self.mesh_construction = mesh_construction
        self.version = getattr(embreex, "__version__", None) or _dist_version("embreex")
        self.threads = 1  # embreex casts rays one by one on the calling thread
        self.euclidean = self._probe_euclidean()

    def _run(self, scene, origins: np.ndarray, directions: np.ndarray) -> np.ndarray:
        """Closest-hit distance per ray as embreex reports it; inf for a miss."""
        res = scene.run(origins, directions, output=1)
        dist = np.asarray(res["tfar"] if "tfar" in res else res["distance"], dtype=np.float32)
        gid = np.asarray(res["geomID"] if "geomID" in res else res["geom_id"])
        out = dist.astype(np.float32, copy=True)
        out[(gid < 0) | ~(out < _EMBREEX_MISS)] = np.inf
        return out

    def _probe_euclidean(self) -> bool:
        """True if embreex returns Euclidean distances rather than the parametric t."""
        scene = self.rtcore_scene.EmbreeScene()
        tri = np.array([[[-1, -1, 0], [1, -1, 0], [0, 1, 0]]], dtype=np.float32)
        self.mesh_construction.TriangleMesh(scene, tri)
        d = self._run(scene, np.array([[0, 0, 1]], np.float32), np.array([[0, 0, -2]], np.float32))[0]
        if abs(d - 0.5) < 1e-4:
            return False
        if abs(d - 1.0) < 1e-4:
            return True
        raise RuntimeError(f"embreex distance probe returned {d}, expected 0.5 or 1.0")

    def build(self, tris: np.ndarray) -> None:
        self.scene = self.rtcore_scene.EmbreeScene()
        self.mesh_construction.TriangleMesh(self.scene, np.ascontiguousarray(tris, dtype=np.float32))
        # Commit happens on the first run: force it so it is timed as build.
        v = tris[0, 0]
        self.scene.run(np.array([[v[0], v[1], v[2] + 1.0]], np.float32),
                       np.array([[0.0, 0.0, -1.0]], np.float32), output=1)

    def prepare(self, rays: np.ndarray) -> None:
        self.origins = np.ascontiguousarray(rays[:, :3], dtype=np.float32)
        d = np.ascontiguousarray(rays[:, 3:], dtype=np.float32)
        if self.euclidean:
            self.norms = np.linalg.norm(d.astype(np.float64), axis=1).astype(np.float32)
            self.directions = np.ascontiguousarray(d / self.norms[:, None], dtype=np.float32)
        else:
            self.norms = None
            self.directions = d

    def cast(self):
        return self._run(self.scene, self.origins, self.directions)

    def t_hit(self, result) -> np.ndarray:
        t = np.asarray(result, dtype=np.float32)
        if self.norms is not None:
            t = t / self.norms  # Euclidean distance along the unit ray -> t in units of |d|
        return t.reshape(-1)


def _dist_version(name: str) -> str:
    try:
        from importlib.metadata import version

        return version(name)
    except Exception:  # noqa: BLE001
        return "unknown"


def make_backend(choice: str, threads: int):
    """Returns (backend, None) or (None, reason)."""
    order = {"auto": [Open3DBackend, EmbreexBackend], "open3d": [Open3DBackend],
             "embreex": [EmbreexBackend]}[choice]
    reasons = []
    for cls in order:
        try:
            return cls(threads), None
        except (ImportError, OSError) as e:
            reasons.append(f"{cls.name}: import failed ({e})")
    return None, "; ".join(reasons)


# -------------------------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--dir", required=True, help="folder with meta.json, triangles.f32, rays.f32")
    ap.add_argument("--reps", type=int, default=5, help="timed repetitions (default 5)")
    ap.add_argument("--threads", type=int, default=1, help="threads for casting (default 1)")
    ap.add_argument("--backend", choices=["auto", "open3d", "embreex"], default="auto")
    args = ap.parse_args(argv)
    if args.reps < 1:
        ap.error("--reps must be >= 1")
    if args.threads < 1:
        ap.error("--threads must be >= 1")

    try:
        meta, tris, rays = load_inputs(args.dir)
    except InputError as e:
        print(f"embree_peer: {e}", file=sys.stderr)
        return 2

    backend, reason = make_backend(args.backend, args.threads)
    if backend is None:
        print(json.dumps({"available": False, "reason": reason}))
        return 0

    t0 = time.perf_counter()
    backend.build(tris)
    build_s = time.perf_counter() - t0

    backend.prepare(rays)
    times = []
    result = None
    for _ in range(args.reps):
        t0 = time.perf_counter()
        result = backend.cast()
        times.append(time.perf_counter() - t0)

    t_hit = backend.t_hit(result)
    if t_hit.size != rays.shape[0]:
        print(f"embree_peer: backend returned {t_hit.size} hits for {rays.shape[0]} rays", file=sys.stderr)
        return 1
    out_path = os.path.join(args.dir, "t_hit.f32")
    t_hit.astype("<f4").tofile(out_path)

    n_rays = int(rays.shape[0])
    best = min(times)
    rate = n_rays / best if best > 0 else float("inf")
    print(json.dumps({
        "available": True,
        "backend": backend.name,
        "version": str(backend.version),
        "threads": backend.threads,
        "rays": n_rays,
        "triangles": int(tris.shape[0]),
        "hits": int(np.count_nonzero(np.isfinite(t_hit))),
        "build_seconds": build_s,
        "best_seconds": best,
        "median_seconds": statistics.median(times),
        "rays_per_s": rate,
        "rays_per_s_per_core": rate / backend.threads,
    }))
    return 0


if __name__ == "__main__":
    sys.exit(main())

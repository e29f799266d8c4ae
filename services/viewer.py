"""A live view of a running reconstruction in the browser: the cloud's mesh, the edges' cameras.

``serve_viewer(connect, http_port, site)`` joins Zenoh as a client of the router at
``connect`` and keeps a :class:`ViewerState` up to date from:

- mesh-update events on ``Keys(site).mesh()`` (:class:`proto.MeshUpdate`): each one (and one
  query at start, so the viewer also works after a run ended) triggers a
  ``session.get(Keys(site).mesh())`` whose reply is a :class:`proto.MeshBlob` with PLY bytes;
- every node's telemetry (``Keys(site).telemetry_all()``, :class:`proto.Telemetry`): each
  edge's current placement;
- the nodes' status queryables, polled every second (:func:`services.runtime.query_statuses`):
  each edge's last camera pose ``T_edge_cam_last`` and the cloud's ``edges[e]["T_world_edge"]``,
  so that ``T_world_cam = T_world_edge · T_edge_cam`` places the camera in the world.

It serves, on 127.0.0.1 only (the page has no authentication): ``/`` a self-contained WebGL
page (no CDN: plain JavaScript in ``viewer_static/index.html``), ``/mesh.bin`` the latest mesh
in a compact binary layout (:func:`pack_mesh`) and ``/state.json`` (mesh seq, edges, poses,
placements). The page polls ``/state.json`` every second and refetches the mesh when its seq
changes. :class:`ViewerState` and :func:`make_server` work without Zenoh, for tests and for
showing a mesh file (``ViewerState.set_mesh`` then ``make_server``).
"""

from __future__ import annotations

import json
import logging
import math
import struct
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from proto import MeshBlob, MeshUpdate, NodeStatus, Telemetry

__all__ = [
    "MESH_MAGIC",
    "ViewerError",
    "ViewerState",
    "make_server",
    "pack_mesh",
    "serve_viewer",
    "unpack_mesh",
]

log = logging.getLogger("edgerecon.viewer")

#: First 8 bytes of ``/mesh.bin``; the layout version is in the name.
MESH_MAGIC = b"ERMESH01"
_HEADER = struct.Struct("<8sIII")  # magic, seq (mod 2^32), n_vertices, n_triangles
MAX_TRIANGLES = 300_000
STATUS_INTERVAL_S = 1.0
#: Without events (a cloud that started before us, a lost event), retry the mesh this often.
MESH_RETRY_S = 5.0
#: How often a view started before the router tries to reach it again.
ROUTER_RETRY_S = 1.0
_TRAIL_STEP_M = 0.005
_DEFAULT_UP = (0.0, -1.0, 0.0)  # the world is the anchor edge's first camera: y points down


class ViewerError(ValueError):
    """Bad viewer input: a mesh or pose that cannot be shown, a malformed mesh binary."""


# ----------------------------------------------------------------------------- mesh binary


def pack_mesh(vertices: np.ndarray, colours_u8: np.ndarray, triangles: np.ndarray, seq: int) -> bytes:
    """The ``/mesh.bin`` layout, little-endian, every section 4-byte aligned:

    ``magic[8] "ERMESH01" | u32 seq | u32 n_vertices | u32 n_triangles`` then
    ``f32 positions[n_vertices*3]``, ``u8 colours[n_vertices*3]`` (RGB) padded with zeros to a
    multiple of 4 bytes, and ``u32 indices[n_triangles*3]``. 15 bytes per vertex and 12 per
    triangle: a 300k-triangle mesh is about 5.9 MB, parsed by the page with typed-array views.
    """
    v = np.ascontiguousarray(vertices, dtype="<f4").reshape(-1, 3)
    c = np.ascontiguousarray(colours_u8, dtype=np.uint8).reshape(-1, 3)
    t = np.ascontiguousarray(triangles, dtype="<u4").reshape(-1, 3)
    if len(c) != len(v):
        raise ViewerError(f"{len(c)} colours for {len(v)} vertices")
    if len(t) and int(t.max()) >= len(v):
        raise ViewerError("triangle indices point past the vertex array")
    pad = (-c.nbytes) % 4
    header = _HEADER.pack(MESH_MAGIC, int(seq) % (1 << 32), len(v), len(t))
    return b"".join([header, v.tobytes(), c.tobytes(), b"\0" * pad, t.tobytes()])


def unpack_mesh(data: bytes) -> tuple[int, np.ndarray, np.ndarray, np.ndarray]:
    """Inverse of :func:`pack_mesh`: ``(seq, vertices f32 (V,3), colours u8 (V,3), triangles u32 (T,3))``."""
    if len(data) < _HEADER.size:
        raise ViewerError(f"mesh binary of {len(data)} bytes is shorter than its {_HEADER.size}-byte header")
    magic, seq, nv, nt = _HEADER.unpack_from(data)
    if magic != MESH_MAGIC:
        raise ViewerError(f"mesh binary has magic {magic!r}, not {MESH_MAGIC!r}")
    pad = (-(3 * nv)) % 4
    want = _HEADER.size + 12 * nv + 3 * nv + pad + 12 * nt
    if len(data) != want:
        raise ViewerError(f"mesh binary has {len(data)} bytes, its header says {want}")
    off = _HEADER.size
    v = np.frombuffer(data, dtype="<f4", count=3 * nv, offset=off).reshape(nv, 3)
    off += 12 * nv
    c = np.frombuffer(data, dtype=np.uint8, count=3 * nv, offset=off).reshape(nv, 3)
    off += 3 * nv + pad
    t = np.frombuffer(data, dtype="<u4", count=3 * nt, offset=off).reshape(nt, 3)
    return int(seq), v, c, t


def _mesh_from_ply(ply: bytes) -> Any:
    """An Open3D legacy mesh from PLY bytes (Open3D 0.20 reads meshes from files only)."""
    import open3d as o3d

    with tempfile.TemporaryDirectory(prefix="edgerecon-viewer-") as tmp:
        path = Path(tmp) / "mesh.ply"
        path.write_bytes(ply)
        mesh = o3d.io.read_triangle_mesh(str(path))
    return mesh


# ----------------------------------------------------------------------------- state


def _pose(value: Any, what: str) -> np.ndarray | None:
    """A finite 4×4 matrix from a nested list, or ``None`` when absent."""
    if value is None:
        return None
    T = np.asarray(value, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise ViewerError(f"{what} must be a finite 4x4 matrix, got shape {T.shape}")
    return T


@dataclass
class _Edge:
    placement: str | None = None
    placement_unix_s: float | None = None
    state: str | None = None
    profile: str | None = None
    fps: float | None = None
    frames_done: int | None = None
    frames_total: int | None = None
    T_edge_cam: np.ndarray | None = None
    T_world_edge: np.ndarray | None = None
    joined: bool = False
    trail_edge_m: list[tuple[float, float, float]] = field(default_factory=list)  # in the edge's frame
    down_sum_edge: np.ndarray = field(default_factory=lambda: np.zeros(3))  # camera y axes, summed
    down_count: int = 0


class ViewerState:
    """What the page shows: the latest mesh (already packed) and each edge's camera and placement.

    Thread-safe: Zenoh callbacks and the poller write, HTTP handler threads read. Heavy work
    (PLY parsing, decimation, packing) happens in the writer's thread before the lock is taken.
    """

    def __init__(self, max_triangles: int = MAX_TRIANGLES, trail_points: int = 2000) -> None:
        if max_triangles < 1 or trail_points < 0:
            raise ViewerError(
                f"max_triangles must be >= 1 and trail_points >= 0, got {max_triangles}, {trail_points}"
            )
        self.max_triangles = int(max_triangles)
        self.trail_points = int(trail_points)
        self._lock = threading.Lock()
        self._mesh_bin: bytes | None = None
        self._mesh_info: dict[str, Any] | None = None
        self._mesh_event: dict[str, Any] | None = None
        self._edges: dict[str, _Edge] = {}
        self._cloud: dict[str, Any] = {}
        self._source = ""
        self._error: str | None = None

    # -- writers -----------------------------------------------------------------------------
    def set_source(self, text: str) -> None:
        """Where the state comes from (shown on the page), e.g. the router endpoint."""
        with self._lock:
            self._source = str(text)

    def set_error(self, text: str | None) -> None:
        """The last problem talking to the system (shown on the page), or ``None`` once fixed."""
        with self._lock:
            self._error = text

    @property
    def mesh_seq(self) -> int | None:
        """Seq of the mesh being served, ``None`` before the first one."""
        with self._lock:
            return None if self._mesh_info is None else int(self._mesh_info["seq"])

    def set_mesh(self, mesh: Any, seq: int, unix_s: float | None = None) -> None:
        """Serve ``mesh`` (Open3D legacy or tensor TriangleMesh) as mesh number ``seq``.

        Meshes above ``max_triangles`` are decimated (quadric error, Open3D) so that a browser
        on a laptop can still orbit them; vertex colours survive, a mesh without them is grey.
        """
        import open3d as o3d

        if isinstance(mesh, o3d.t.geometry.TriangleMesh):
            mesh = mesh.to_legacy()
        if not isinstance(mesh, o3d.geometry.TriangleMesh):
            raise ViewerError(f"set_mesh needs an open3d TriangleMesh, got {type(mesh).__name__}")
        if int(seq) != seq or seq < 0:
            raise ViewerError(f"seq must be a non-negative integer, got {seq}")
        n_source = len(mesh.triangles)
        decimated = False
        if n_source > self.max_triangles:
            mesh = mesh.simplify_quadric_decimation(self.max_triangles)
            mesh.remove_unreferenced_vertices()
            decimated = True
        v = np.asarray(mesh.vertices, dtype=np.float64)
        t = np.asarray(mesh.triangles, dtype=np.int64)
        if len(v) and not np.all(np.isfinite(v)):
            raise ViewerError("mesh has non-finite vertex coordinates")
        if mesh.has_vertex_colors():
            c = np.round(np.clip(np.asarray(mesh.vertex_colors), 0.0, 1.0) * 255.0).astype(np.uint8)
        else:
            c = np.full((len(v), 3), 190, dtype=np.uint8)
        blob = pack_mesh(v, c, t, int(seq))
        info = {
            "seq": int(seq),
            "unix_s": float(unix_s if unix_s is not None else time.time()),
            "vertices": len(v),
            "triangles": len(t),
            "source_triangles": n_source,
            "decimated": decimated,
            "bytes": len(blob),
            "bounds_min_m": v.min(axis=0).tolist() if len(v) else None,
            "bounds_max_m": v.max(axis=0).tolist() if len(v) else None,
        }
        with self._lock:
            self._mesh_bin = blob
            self._mesh_info = info

    def set_mesh_blob(self, blob: MeshBlob) -> bool:
        """Serve the mesh of a :class:`proto.MeshBlob`; ``False`` if it held no PLY (no mesh yet)."""
        if not blob.ply:
            return False
        mesh = _mesh_from_ply(bytes(blob.ply))
        self.set_mesh(mesh, blob.seq, blob.unix_s)
        return True

    def set_mesh_event(self, upd: MeshUpdate) -> None:
        """Remember the last mesh-update event (fragments fused, edges joined) for the legend."""
        d = upd.model_dump(mode="json")
        with self._lock:
            self._mesh_event = d

    def _edge(self, edge_id: str) -> _Edge:
        return self._edges.setdefault(edge_id, _Edge())

    def set_telemetry(self, tel: Telemetry) -> None:
        """An edge's placement (where its work runs) from its telemetry; other roles are ignored."""
        if tel.role != "edge":
            return
        with self._lock:
            e = self._edge(tel.node_id)
            e.placement = tel.placement
            e.placement_unix_s = tel.unix_s
            e.profile = tel.profile or e.profile

    def set_edge_pose(self, edge_id: str, T_edge_cam: Any, T_world_edge: Any = None) -> None:
        """An edge's last camera pose in its own frame and, once it joined, its place in the world."""
        T_ec = _pose(T_edge_cam, "T_edge_cam")
        T_we = _pose(T_world_edge, "T_world_edge")
        with self._lock:
            e = self._edge(edge_id)
            if T_ec is not None:
                e.T_edge_cam = T_ec
                p = tuple(float(x) for x in T_ec[:3, 3])
                if not e.trail_edge_m or math.dist(e.trail_edge_m[-1], p) > _TRAIL_STEP_M:
                    e.trail_edge_m.append(p)
                    e.down_sum_edge += T_ec[:3, 1]
                    e.down_count += 1
                    del e.trail_edge_m[: max(0, len(e.trail_edge_m) - self.trail_points)]
            if T_we is not None:
                e.T_world_edge = T_we
                e.joined = True

    def set_statuses(self, statuses: dict[str, NodeStatus]) -> None:
        """Camera poses, joins and progress from the nodes' statuses (as ``query_statuses`` returns)."""
        cloud_edges: dict[str, Any] = {}
        for st in statuses.values():
            if st.role == "cloud":
                edges = st.stats.get("edges")
                if isinstance(edges, dict):
                    cloud_edges = edges
                with self._lock:
                    self._cloud = {
                        "node_id": st.node_id,
                        "state": st.state,
                        "fragments_received": st.stats.get("fragments_received"),
                        "fragments_fused": st.stats.get("fragments_fused"),
                        "anchor_edge": st.stats.get("anchor_edge"),
                        "mesh_seq": (st.stats.get("mesh") or {}).get("seq")
                        if isinstance(st.stats.get("mesh"), dict)
                        else None,
                    }
        for st in statuses.values():
            if st.role != "edge":
                continue
            s = st.stats
            ce = cloud_edges.get(st.node_id) if isinstance(cloud_edges.get(st.node_id), dict) else {}
            try:
                self.set_edge_pose(st.node_id, s.get("T_edge_cam_last"), ce.get("T_world_edge"))
            except ViewerError as e:
                log.warning("status of %s: %s", st.node_id, e)
            with self._lock:
                e = self._edge(st.node_id)
                e.state = st.state
                e.fps = s.get("fps") if isinstance(s.get("fps"), int | float) else None
                e.frames_done = s.get("frames_done") if isinstance(s.get("frames_done"), int) else None
                e.frames_total = s.get("frames_total") if isinstance(s.get("frames_total"), int) else None
                e.profile = s.get("profile") or e.profile
                if e.placement is None and isinstance(s.get("placement"), str):
                    e.placement = s["placement"]
                e.joined = e.joined or bool(ce.get("joined"))
        # Edges the cloud knows but that no longer answer (finished and gone): keep their joins.
        for eid, ce in cloud_edges.items():
            if isinstance(ce, dict) and ce.get("T_world_edge") is not None:
                try:
                    self.set_edge_pose(eid, None, ce["T_world_edge"])
                except ViewerError as e:
                    log.warning("cloud's T_world_edge of %s: %s", eid, e)

    # -- readers -----------------------------------------------------------------------------
    def mesh_bin(self) -> bytes | None:
        """The latest mesh in the :func:`pack_mesh` layout, ``None`` before the first mesh."""
        with self._lock:
            return self._mesh_bin

    def _up(self) -> list[float]:
        """World up: opposite the mean down axis (camera y) of every camera pose seen so far.

        Hand-held and robot cameras are held roughly level, so their y axes average to the
        world's down; one pose alone would tilt "up" by the camera's pitch.
        """
        down = np.zeros(3)
        n_poses = 0
        for e in self._edges.values():
            if e.T_world_edge is not None and e.down_count:
                down += e.T_world_edge[:3, :3] @ e.down_sum_edge
                n_poses += e.down_count
        if n_poses:
            n = float(np.linalg.norm(down)) / n_poses
            if n > 0.3:
                return (-down / np.linalg.norm(down)).tolist()
        return list(_DEFAULT_UP)

    def state(self) -> dict[str, Any]:
        """The ``/state.json`` document (JSON-ready).

        ``edges[e].T_world_cam`` is row-major 4×4 (16 numbers) or ``null`` until the edge
        joined the world; ``trail_m`` its recent camera positions in the world.
        """
        with self._lock:
            edges: dict[str, Any] = {}
            for eid in sorted(self._edges):
                e = self._edges[eid]
                T_wc = None
                trail: list[list[float]] = []
                if e.T_world_edge is not None and e.T_edge_cam is not None:
                    T_wc = (e.T_world_edge @ e.T_edge_cam).reshape(-1).tolist()
                if e.T_world_edge is not None and e.trail_edge_m:
                    P = np.asarray(e.trail_edge_m)
                    trail = (P @ e.T_world_edge[:3, :3].T + e.T_world_edge[:3, 3]).tolist()
                edges[eid] = {
                    "placement": e.placement,
                    "placement_unix_s": e.placement_unix_s,
                    "state": e.state,
                    "profile": e.profile,
                    "fps": e.fps,
                    "frames_done": e.frames_done,
                    "frames_total": e.frames_total,
                    "joined": e.joined,
                    "T_world_cam": T_wc,
                    "trail_m": trail,
                }
            return {
                "unix_s": time.time(),
                "source": self._source,
                "error": self._error,
                "mesh": dict(self._mesh_info) if self._mesh_info is not None else None,
                "mesh_event": self._mesh_event,
                "cloud": dict(self._cloud),
                "edges": edges,
                "up": self._up(),
            }


# ----------------------------------------------------------------------------- HTTP


def _page() -> bytes:
    try:
        return resources.files("services").joinpath("viewer_static/index.html").read_bytes()
    except (FileNotFoundError, ModuleNotFoundError) as e:  # a wheel built without package data
        raise ViewerError(f"viewer page not installed (services/viewer_static/index.html): {e}") from None


def make_server(state: ViewerState, port: int = 0, host: str = "127.0.0.1") -> ThreadingHTTPServer:
    """An HTTP server (not yet serving) for ``state``: call ``serve_forever()`` in some thread.

    ``port=0`` picks a free port (read it from ``server.server_address[1]``).
    """
    page = _page()

    class Handler(BaseHTTPRequestHandler):
        server_version = "edgerecon-viewer/1"

        def _send(self, code: int, body: bytes, ctype: str) -> None:
            self.send_response(code)
            self.send_header("Content-Type", ctype)
            self.send_header("Content-Length", str(len(body)))
            self.send_header("Cache-Control", "no-store")
            self.end_headers()
            self.wfile.write(body)

        def do_GET(self) -> None:
            path = self.path.split("?", 1)[0]
            try:
                if path in ("/", "/index.html"):
                    self._send(HTTPStatus.OK, page, "text/html; charset=utf-8")
                elif path == "/state.json":
                    body = json.dumps(state.state(), allow_nan=False).encode()
                    self._send(HTTPStatus.OK, body, "application/json")
                elif path == "/mesh.bin":
                    blob = state.mesh_bin()
                    if blob is None:
                        self._send(HTTPStatus.NOT_FOUND, b"no mesh yet\n", "text/plain")
                    else:
                        self._send(HTTPStatus.OK, blob, "application/octet-stream")
                else:
                    self._send(HTTPStatus.NOT_FOUND, b"not found\n", "text/plain")
            except (BrokenPipeError, ConnectionResetError):
                pass  # the browser went away mid-response (page reload)

        def log_message(self, format: str, *args: Any) -> None:
            log.debug("http %s: " + format, self.address_string(), *args)

    server = ThreadingHTTPServer((host, int(port)), Handler)
    server.daemon_threads = True
    return server


# ----------------------------------------------------------------------------- Zenoh


def _fetch_mesh(session: Any, keys: Any, state: ViewerState) -> bool:
    """Ask the cloud's mesh queryable for the latest mesh; ``True`` if a new one is now served."""
    from proto import ProtoError, decode

    for rep in session.get(keys.mesh(), timeout=10.0):
        if rep.ok is None:
            continue
        try:
            blob = decode(rep.ok.payload.to_bytes(), MeshBlob)
        except ProtoError as e:
            log.warning("mesh reply not a MeshBlob: %s", e)
            continue
        if blob.seq == state.mesh_seq:
            return False
        if state.set_mesh_blob(blob):
            log.info("mesh %d: %s", blob.seq, state.state()["mesh"])
            return True
    return False


def serve_viewer(connect: str, http_port: int, site: str) -> None:
    """Serve the live view of site ``site`` (router at ``connect``) on 127.0.0.1:``http_port``.

    Blocks until Ctrl-C (or SIGTERM's KeyboardInterrupt-free exit of the process).
    """
    import zenoh

    from proto import Keys, ProtoError, decode
    from services.config import ZenohSection
    from services.runtime import query_statuses, zenoh_config

    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s viewer: %(message)s")
    try:
        keys = Keys(site)
        conf = zenoh_config(ZenohSection(mode="client", connect=[connect]))
    except (ProtoError, ValueError) as e:  # a bad site name; an endpoint zenoh cannot read
        raise ViewerError(str(e)) from None
    state = ViewerState()
    state.set_source(f"{connect} (site {site})")
    stop = threading.Event()
    wake = threading.Event()
    wake.set()  # one fetch at start: the run may be over and no event will come

    def on_mesh_event(sample: zenoh.Sample) -> None:
        try:
            upd = decode(sample.payload.to_bytes(), MeshUpdate)
        except ProtoError as e:
            log.debug("mesh key sample is not a MeshUpdate: %s", e)
            return
        state.set_mesh_event(upd)
        wake.set()  # the fetch runs in the poller: never block a Zenoh callback on a query

    def on_telemetry(sample: zenoh.Sample) -> None:
        try:
            state.set_telemetry(decode(sample.payload.to_bytes(), Telemetry))
        except ProtoError as e:
            log.debug("telemetry sample undecodable: %s", e)

    try:
        server = make_server(state, http_port)
    except OSError as e:
        raise ViewerError(f"cannot serve the viewer on 127.0.0.1:{http_port}: {e}") from None
    # The page is served at once, even before the router answers: a view started before the
    # system (or across a router restart) says what it waits for and connects when it can.
    http = threading.Thread(target=server.serve_forever, kwargs={"poll_interval": 0.5}, daemon=True)
    http.start()
    host, port = server.server_address[:2]
    print(
        f"edgerecon viewer: http://{host}:{port}/  (router {connect}, site {site}; Ctrl-C to stop)",
        file=sys.stderr,
        flush=True,
    )
    session = None
    try:
        while session is None:
            try:
                session = zenoh.open(conf)
            except zenoh.ZError as e:
                state.set_error(f"waiting for the router at {connect}: {e}")
                log.info("router at %s not reachable yet; retrying", connect)
                time.sleep(ROUTER_RETRY_S)
        state.set_error(None)

        def poll() -> None:
            last_try = 0.0
            while not stop.is_set():
                woke = wake.wait(STATUS_INTERVAL_S)
                wake.clear()
                if stop.is_set():
                    break
                try:
                    statuses = query_statuses(session, keys, timeout_s=2.0)
                    state.set_statuses(statuses)
                    cloud_seq = state.state()["cloud"].get("mesh_seq")
                    behind = isinstance(cloud_seq, int) and cloud_seq != state.mesh_seq
                    retry = state.mesh_seq is None and time.time() - last_try > MESH_RETRY_S
                    if woke or behind or retry:
                        last_try = time.time()
                        _fetch_mesh(session, keys, state)
                    state.set_error(None if statuses else "no node answered the status query")
                except Exception as e:  # keep serving the last state whatever one poll hit
                    log.warning("poll failed: %s", e)
                    state.set_error(f"{type(e).__name__}: {e}")

        subs = [
            session.declare_subscriber(keys.mesh(), on_mesh_event),
            session.declare_subscriber(keys.telemetry_all(), on_telemetry),
        ]
        poller = threading.Thread(target=poll, name="viewer-poll", daemon=True)
        poller.start()
        try:
            while http.is_alive():
                http.join(0.5)
        finally:
            stop.set()
            wake.set()
            poller.join(timeout=5.0)
            for sub in subs:
                sub.undeclare()
    except KeyboardInterrupt:
        pass
    finally:
        stop.set()
        server.shutdown()
        server.server_close()
        if session is not None:
            session.close()

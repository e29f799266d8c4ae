"""End-to-end sealing in a real run: what the router carries is sealed, what is forged is refused.

A local run with ``run.seal`` (a fresh key for every node): the fragments on the wire are sealed
envelopes, the cloud opens and fuses every one of them, the edges report what sealing cost
(``seal_ms_total``, ``energy_security_j``), and two forged fragments on an edge's key (one plain,
one sealed with another key) are refused as unauthenticated without disturbing the run.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from edge_node.sources.synthetic import SyntheticConfig, SyntheticSource
from edge_node.sources.tum import write_tum_folder
from proto import Fragment, Keys, encode
from proto.sealing import generate_key, is_sealed, seal
from services.config import Settings
from services.orchestrator import free_port, run_local
from services.runtime import zenoh_config

pytestmark = pytest.mark.integration


def _forged(edge_id: str, seq: int) -> Fragment:
    n, R = 1, 8
    return Fragment(
        edge_id=edge_id,
        seq=seq,
        voxel_size_m=0.02,
        block_resolution=R,
        sdf_trunc_m=0.08,
        block_keys=np.zeros((n, 3), np.int32),
        tsdf_q=np.zeros((n, R, R, R), np.int8),
        weight_q=np.full((n, R, R, R), 9, np.uint8),
        color_q=np.zeros((n, R, R, R, 3), np.uint8),
        T_edge_frag=np.eye(4),
        frame_indices=np.array([0], np.int64),
        frame_timestamps_s=np.array([0.0]),
        T_frag_cam=np.eye(4)[None],
        keypoints_xyz=np.zeros((0, 3), np.float32),
        descriptors=np.zeros((0, 32), np.uint8),
        keypoint_frame=np.zeros(0, np.int32),
        created_unix_s=1.0,
    )


def _watch_and_forge(port: int, stop: threading.Event, out: dict) -> None:
    """Record whether fragments on the wire are sealed; put two forged ones once the cloud is up."""
    settings = Settings()
    settings.zenoh.connect = [f"tcp/127.0.0.1:{port}"]
    keys = Keys(settings.site)
    deadline = time.time() + 120
    session = None
    while session is None and not stop.is_set() and time.time() < deadline:
        try:
            session = zenoh.open(zenoh_config(settings.zenoh))
        except zenoh.ZError:
            time.sleep(0.2)
    if session is None:
        return
    seen: list[bool] = []
    forged_keys = {keys.fragment("edge0", 900), keys.fragment("edge0", 901)}

    def on_fragment(s: zenoh.Sample) -> None:
        if str(s.key_expr) not in forged_keys:  # our own puts come back to us too
            seen.append(is_sealed(s.payload.to_bytes()))

    try:
        sub = session.declare_subscriber(keys.fragments_all(), on_fragment)
        while not stop.is_set() and time.time() < deadline and not seen:
            time.sleep(0.1)
        if seen:  # the cloud is up and edge0 streams: forge two fragments on edge0's keys
            plain = encode(_forged("edge0", 900))
            session.put(keys.fragment("edge0", 900), plain, congestion_control=zenoh.CongestionControl.BLOCK)
            k = keys.fragment("edge0", 901)  # sealed, bound to its key, but with another key
            wrong = seal(encode(_forged("edge0", 901)), generate_key(), k.encode())
            session.put(k, wrong, congestion_control=zenoh.CongestionControl.BLOCK)
            out["forged"] = 2
        stop.wait(60)
        sub.undeclare()
    finally:
        out["sealed_on_wire"] = list(seen)
        session.close()


def test_sealed_run_fuses_everything_and_refuses_forgeries(tmp_path: Path) -> None:
    cfg = SyntheticConfig.from_preset("room", frames=60, laps=1.0, width=160, height=120, fps_hz=10.0)
    src = SyntheticSource(cfg)
    scene = tmp_path / "scene"
    write_tum_folder(scene, src, fps_hz=src.fps_hz, gt_mesh=src.visible_mesh())
    settings = Settings()
    settings.run.quiet = True
    settings.run.seal = True
    settings.run.port = free_port()
    settings.edge.params.fragment_frames = 10
    settings.edge.follow_scheduler = False  # local fusion: this test is about the fragments
    settings.edge.realtime = True
    stop = threading.Event()
    out: dict = {}
    watcher = threading.Thread(target=_watch_and_forge, args=(settings.run.port, stop, out))
    watcher.start()
    try:
        report = run_local(settings, str(scene), tmp_path / "run", n_edges=1)
    finally:
        stop.set()
        watcher.join(90)
    e = report["per_edge"]["edge0"]
    assert e["sealing"] is True and e["seal_ms_total"] > 0 and e["energy_security_j"] > 0
    assert out.get("sealed_on_wire") and all(out["sealed_on_wire"]), out
    cloud = report["cloud"]
    assert cloud["sealing"] is True
    assert cloud["fragments_fused"] == e["fragments"], (cloud, e)
    assert out.get("forged") == 2
    assert cloud["payloads_unauthenticated"] == 2
    log = (tmp_path / "run" / "run" / "logs" / "cloud.log").read_text()
    assert "not authenticated" in log
    # The store holds opened fragments (one format, reloadable after a restart).
    assert (tmp_path / "run" / "run" / "sealing.key").exists()

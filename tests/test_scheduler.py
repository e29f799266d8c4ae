"""Tests of the scheduler package: cost formulas, profiles, DVFS choice, assignment, hysteresis.

Numbers are hand-computed; the arithmetic is in the comments next to each expectation.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import random
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import pytest

from scheduler import (
    CLOUD,
    LOCAL,
    PEER_PREFIX,
    CostModelError,
    DeviceProfile,
    DvfsLevel,
    EdgeObservation,
    PolicyError,
    ProfileError,
    Scheduler,
    TargetObservation,
    Weights,
    assign,
    cache_hit_ratio,
    choose_dvfs_level,
    collab_cost,
    dvfs_energy_j,
    edp_js,
    energy_j,
    evaluate_option,
    latency_s,
    list_profiles,
    load_profile,
    offload_cost,
    options_for,
    parse_placement,
    transfer_time_s,
)

if TYPE_CHECKING:
    from proto import Telemetry

SHIPPED = ["bench-host", "cloud-gpu-server", "jetson-orin-nano", "laptop-cpu", "raspberry-pi-5"]


# --- fixtures: small hand-checkable profiles ------------------------------------------------


def toy_edge_profile(**changes: object) -> DeviceProfile:
    # C_eff = 1e-9 F; top level 2 GHz at 1.0 V: C·V²·f = 1e-9·1·2e9 = 2 W = p_active − p_idle.
    # Lower levels: 0.5 GHz at 0.6 V → 1e-9·0.36·0.5e9 = 0.18 W (+1 W idle = 1.18 W);
    #               1 GHz at 0.8 V → 1e-9·0.64·1e9 = 0.64 W (+1 = 1.64 W).
    fields: dict[str, object] = {
        "name": "toy-edge",
        "description": "hand-made test profile (approximate)",
        "sources": ["test"],
        "p_idle_w": 1.0,
        "p_active_w": 3.0,
        "dvfs_levels": [
            {"frequency_hz": 0.5e9, "voltage_v": 0.6, "p_active_w": 1.18},
            {"frequency_hz": 1.0e9, "voltage_v": 0.8, "p_active_w": 1.64},
            {"frequency_hz": 2.0e9, "voltage_v": 1.0, "p_active_w": 3.0},
        ],
        "c_eff_f": 1e-9,
        "radio_j_per_byte": 1e-7,
        "relative_speed": 0.5,
        "battery_wh": 10.0,
        "cores": 4,
    }
    fields.update(changes)
    return DeviceProfile.model_validate(fields)


def toy_server_profile() -> DeviceProfile:
    # Top level 2 GHz at 1 V, C_eff = 2.5e-8 F → 2.5e-8·2e9 = 50 W = 100 − 50.
    return DeviceProfile.model_validate(
        {
            "name": "toy-server",
            "description": "hand-made test server (approximate)",
            "sources": ["test"],
            "p_idle_w": 50.0,
            "p_active_w": 100.0,
            "dvfs_levels": [{"frequency_hz": 2.0e9, "voltage_v": 1.0, "p_active_w": 100.0}],
            "c_eff_f": 2.5e-8,
            "radio_j_per_byte": 1e-9,
            "relative_speed": 10.0,
            "cores": 64,
        }
    )


EDGE_PROFILE = toy_edge_profile()
SERVER_PROFILE = toy_server_profile()


def make_edge(edge_id: str = "e1", **changes: object) -> EdgeObservation:
    fields: dict[str, object] = {
        "edge_id": edge_id,
        "profile": EDGE_PROFILE,
        "fps_target": 10.0,
        "t_exec_local_s": 0.04,
        "current_frequency_hz": 2.0e9,
        "frame_bytes_offload": 50_000,
        "fragment_bytes_per_frame": 12_500,
        "link_rate_bps": 10e6,
        "rtt_s": 0.02,
        "battery_pct": None,
        "unix_s": 100.0,
        "t_encode_s": 0.005,
    }
    fields.update(changes)
    return EdgeObservation(**fields)  # type: ignore[arg-type]


def make_target(target_id: str = "c", kind: str = "cloud", **changes: object) -> TargetObservation:
    fields: dict[str, object] = {
        "target_id": target_id,
        "kind": kind,
        "profile": SERVER_PROFILE,
        "capacity_fps": 100.0,
        "load_fps": 20.0,
        "link_rate_bps": 1e9,
        "t_exec_s_per_frame": 0.01,
        "unix_s": 100.0,
    }
    fields.update(changes)
    return TargetObservation(**fields)  # type: ignore[arg-type]


# --- cost formulas --------------------------------------------------------------------------


def test_transfer_and_latency_hand_computed() -> None:
    # 1 MB over 8 Mbit/s: 8·1e6 / 8e6 = 1 s.
    assert transfer_time_s(1_000_000, 8e6) == pytest.approx(1.0)
    # L = 8·250 000 / 100e6 + 0.02 = 0.02 + 0.02 = 0.04 s.
    assert latency_s(250_000, 100e6, 0.02) == pytest.approx(0.04)
    assert latency_s(0, 1.0, 0.3) == pytest.approx(0.3)


def test_energy_hand_computed() -> None:
    # E = 2 W·0.5 s + 6 W·0.25 s + 5e-8 J/B·1e6 B = 1.0 + 1.5 + 0.05 = 2.55 J.
    assert energy_j(2.0, 0.5, 6.0, 0.25, 5e-8, 1_000_000) == pytest.approx(2.55)
    # Without radio: 1.0 + 1.5 = 2.5 J.
    assert energy_j(2.0, 0.5, 6.0, 0.25) == pytest.approx(2.5)


def test_dvfs_energy_hand_computed() -> None:
    # 1e-9·1.0²·2e9·0.1 = 0.2 J; 1e-9·0.8²·1e9·0.2 = 0.64·0.2 = 0.128 J; total 0.328 J.
    assert dvfs_energy_j(1e-9, [(1.0, 2e9, 0.1), (0.8, 1e9, 0.2)]) == pytest.approx(0.328)
    assert dvfs_energy_j(1e-9, []) == 0.0


def test_offload_cost_edp_collab_cache_hand_computed() -> None:
    # C = 0.5·0.04 + 2.0·2.55 = 0.02 + 5.1 = 5.12.
    assert offload_cost(0.5, 2.0, 0.04, 2.55) == pytest.approx(5.12)
    # EDP = 2.55 J · 0.04 s = 0.102 J·s.
    assert edp_js(2.55, 0.04) == pytest.approx(0.102)
    # C_collab = (0.1 + 1.0) + (0.2 + 3.0) = 4.3.
    assert collab_cost([(0.1, 1.0), (0.2, 3.0)]) == pytest.approx(4.3)
    assert collab_cost([]) == 0.0
    # H = 3/4.
    assert cache_hit_ratio(3, 4) == pytest.approx(0.75)
    assert cache_hit_ratio(0, 0) == 0.0


@pytest.mark.parametrize(
    "call",
    [
        lambda: transfer_time_s(-1, 1e6),
        lambda: transfer_time_s(10, 0),
        lambda: transfer_time_s(10, -5),
        lambda: transfer_time_s(math.nan, 1e6),
        lambda: transfer_time_s(10, math.inf),
        lambda: latency_s(10, 1e6, -0.1),
        lambda: energy_j(-1, 1, 1, 1),
        lambda: energy_j(1, 1, 1, 1, radio_j_per_byte=-1e-9, data_bytes=10),
        lambda: energy_j(1, 1, 1, 1, data_bytes=-1),
        lambda: dvfs_energy_j(-1e-9, []),
        lambda: dvfs_energy_j(1e-9, [(1.0, -2e9, 0.1)]),
        lambda: dvfs_energy_j(1e-9, [(1.0, 2e9)]),
        lambda: offload_cost(-1, 1, 1, 1),
        lambda: offload_cost(1, 1, 1, -1),
        lambda: edp_js(-1, 1),
        lambda: collab_cost([(1.0, -2.0)]),
        lambda: collab_cost([(1.0,)]),
        lambda: cache_hit_ratio(5, 4),
        lambda: cache_hit_ratio(-1, 4),
        lambda: cache_hit_ratio(1.5, 4),
        lambda: energy_j(True, 1, 1, 1),
    ],
)
def test_cost_rejects_bad_inputs(call) -> None:
    with pytest.raises(CostModelError):
        call()
    assert issubclass(CostModelError, ValueError)


# --- profiles -------------------------------------------------------------------------------


def test_shipped_profiles_listed_and_valid() -> None:
    assert list_profiles() == SHIPPED
    for name in SHIPPED:
        profile = load_profile(name)
        assert profile.name == name
        assert "pproximate" in profile.description
        assert profile.sources
        freqs = [level.frequency_hz for level in profile.dvfs_levels]
        assert freqs == sorted(freqs)
        assert profile.top_level.p_active_w == pytest.approx(profile.p_active_w)
        # The TOML files say each level's busy power is p_idle + C_eff·V²·f (rounded).
        for level in profile.dvfs_levels:
            modelled = profile.p_idle_w + profile.c_eff_f * level.voltage_v**2 * level.frequency_hz
            assert level.p_active_w == pytest.approx(modelled, rel=0.01), (name, level)


def test_shipped_profile_figures_are_in_their_stated_ranges() -> None:
    pi = load_profile("raspberry-pi-5")
    assert 2.5 <= pi.p_idle_w <= 3.0 and 7.0 <= pi.p_active_w <= 8.0
    assert pi.top_level.frequency_hz == pytest.approx(2.4e9) and pi.cores == 4
    orin = load_profile("jetson-orin-nano")
    assert [round(level.p_active_w) for level in orin.dvfs_levels if round(level.p_active_w) in (7, 15)] == [
        7,
        15,
    ]
    for wifi in ("raspberry-pi-5", "jetson-orin-nano", "laptop-cpu"):
        assert 1e-8 <= load_profile(wifi).radio_j_per_byte <= 1e-7
    assert load_profile("laptop-cpu").battery_wh is not None
    assert load_profile("cloud-gpu-server").p_active_w >= 200
    bench = load_profile("bench-host")
    assert bench.relative_speed == 1.0 and bench.cores == 2 and bench.battery_wh is None
    # Per-frame time on the Pi = bench time / relative_speed: 51 ms / 0.5 = 102 ms.
    assert pi.scaled_time_s(0.051) == pytest.approx(0.051 / pi.relative_speed)


def test_load_profile_by_path(tmp_path: Path) -> None:
    src = Path(__file__).resolve().parents[1] / "scheduler" / "profiles" / "raspberry-pi-5.toml"
    copy = tmp_path / "my-pi.toml"
    shutil.copy(src, copy)
    assert load_profile(copy) == load_profile("raspberry-pi-5")
    assert load_profile(str(copy)).name == "raspberry-pi-5"


def test_load_profile_errors(tmp_path: Path) -> None:
    with pytest.raises(ProfileError, match="unknown device profile"):
        load_profile("no-such-device")
    with pytest.raises(ProfileError, match="does not exist"):
        load_profile(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [unclosed", encoding="utf-8")
    with pytest.raises(ProfileError, match="not valid TOML"):
        load_profile(bad)
    incomplete = tmp_path / "incomplete.toml"
    incomplete.write_text('name = "x"\np_idle_w = 1.0\n', encoding="utf-8")
    with pytest.raises(ProfileError, match="invalid"):
        load_profile(incomplete)


@pytest.mark.parametrize(
    ("changes", "match"),
    [
        ({"p_idle_w": -1.0}, "p_idle_w"),
        ({"p_idle_w": 3.5}, "must exceed"),
        ({"dvfs_levels": []}, "dvfs_levels"),
        (
            {
                "dvfs_levels": [
                    {"frequency_hz": 2.0e9, "voltage_v": 1.0, "p_active_w": 3.0},
                    {"frequency_hz": 1.0e9, "voltage_v": 0.8, "p_active_w": 1.64},
                ]
            },
            "increasing frequency",
        ),
        (
            {
                "dvfs_levels": [
                    {"frequency_hz": 1.0e9, "voltage_v": 1.1, "p_active_w": 1.64},
                    {"frequency_hz": 2.0e9, "voltage_v": 1.0, "p_active_w": 3.0},
                ]
            },
            "voltage",
        ),
        ({"c_eff_f": 3e-9}, "c_eff_f"),
        ({"p_active_w": 4.0}, "top dvfs level"),
        ({"radio_j_per_byte": -1e-9}, "radio_j_per_byte"),
        ({"relative_speed": 0.0}, "relative_speed"),
        ({"battery_wh": 0.0}, "battery_wh"),
        ({"p_idle_w": math.nan}, "p_idle_w"),
        ({"unexpected": 1}, "unexpected"),
    ],
)
def test_profile_validation_rejects(changes: dict[str, object], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        toy_edge_profile(**changes)


def test_nearest_level() -> None:
    index, level = EDGE_PROFILE.nearest_level(1.1e9)
    assert index == 1 and level.frequency_hz == 1.0e9
    assert EDGE_PROFILE.nearest_level(5e9)[0] == 2
    with pytest.raises(ProfileError):
        EDGE_PROFILE.nearest_level(0.0)
    assert isinstance(EDGE_PROFILE.top_level, DvfsLevel)


# --- DVFS choice ----------------------------------------------------------------------------


def test_choose_dvfs_level_hand_computed() -> None:
    # t_top = 0.1 s at 2 GHz. Times: 0.5 GHz → 0.1·2/0.5 = 0.4 s; 1 GHz → 0.2 s; 2 GHz → 0.1 s.
    # Deadline 0.25 s: 0.4 misses, 0.2 meets → level 1. Period 0.25 s.
    # E_1 = 1e-9·0.8²·1e9·0.2 + 1 W·0.25 = 0.128 + 0.25 = 0.378 J.
    # E_top = 1e-9·1²·2e9·0.1 + 0.25 = 0.2 + 0.25 = 0.45 J; saved 0.072 J.
    choice = choose_dvfs_level(EDGE_PROFILE, 0.1, 0.25)
    assert choice.level_index == 1 and choice.frequency_hz == 1.0e9
    assert choice.t_exec_s == pytest.approx(0.2)
    assert choice.energy_j == pytest.approx(0.378)
    assert choice.energy_top_j == pytest.approx(0.45)
    assert choice.saved_j == pytest.approx(0.072)
    assert choice.meets_deadline

    # Deadline 0.5 s: 0.5 GHz meets (0.4 s). E_0 = 1e-9·0.36·0.5e9·0.4 + 0.5 = 0.072 + 0.5 = 0.572;
    # E_top = 0.2 + 0.5 = 0.7; saved 0.128 J.
    slow = choose_dvfs_level(EDGE_PROFILE, 0.1, 0.5)
    assert slow.level_index == 0
    assert slow.energy_j == pytest.approx(0.572) and slow.saved_j == pytest.approx(0.128)

    # Deadline 0.05 s: nothing meets → top level, period stretched to 0.1 s:
    # E = 0.2 + 1·0.1 = 0.3 J, nothing saved.
    late = choose_dvfs_level(EDGE_PROFILE, 0.1, 0.05)
    assert late.level_index == 2 and not late.meets_deadline
    assert late.energy_j == pytest.approx(0.3) and late.saved_j == 0.0

    # Exactly on the deadline counts as meeting it: 1 GHz takes 0.2 s = deadline.
    assert choose_dvfs_level(EDGE_PROFILE, 0.1, 0.2).level_index == 1


def test_choose_dvfs_level_rejects_bad_input() -> None:
    with pytest.raises(PolicyError):
        choose_dvfs_level(EDGE_PROFILE, -0.1, 0.2)
    with pytest.raises(PolicyError):
        choose_dvfs_level(EDGE_PROFILE, 0.1, 0.0)


# --- evaluating one option ------------------------------------------------------------------


def test_evaluate_local_hand_computed() -> None:
    # Period 0.1 s. Uplink 8·12 500 / 10e6 = 0.01 s; L = 0.01 + 0.04 = 0.05 s.
    # Edge at 2 GHz (3 W busy): 1 W·(0.1 − 0.04) + 3 W·0.04 + 1e-7·12 500
    #   = 0.06 + 0.12 + 0.00125 = 0.18125 J. C = 0.05 + 0.18125 = 0.23125.
    option = evaluate_option(make_edge(), LOCAL, None, Weights())
    assert option.latency_s == pytest.approx(0.05)
    assert option.edge_energy_j == pytest.approx(0.18125)
    assert option.target_energy_j == 0.0
    assert option.energy_j == pytest.approx(0.18125)
    assert option.cost == pytest.approx(0.23125)
    assert option.feasible and option.bottleneck_s == pytest.approx(0.04)

    # At the 1 GHz level (1.64 W busy), measured 0.08 s:
    # 1·0.02 + 1.64·0.08 + 0.00125 = 0.02 + 0.1312 + 0.00125 = 0.15245 J.
    slow = evaluate_option(make_edge(current_frequency_hz=1.0e9, t_exec_local_s=0.08), LOCAL, None, Weights())
    assert slow.edge_energy_j == pytest.approx(0.15245)


def test_evaluate_cloud_hand_computed() -> None:
    # Link min(10e6, 1e9) = 10e6: uplink 8·50 000 / 10e6 = 0.04 s.
    # L = 0.04 + 0.005 (encode) + 0.01 (target) + 0.02 (rtt) = 0.075 s.
    # Edge: 1 W·(0.1 − 0.005) + 3 W·0.005 + 1e-7·50 000 = 0.095 + 0.015 + 0.005 = 0.115 J.
    # Target: 100 W·0.01 + 1e-9·50 000 = 1.0 + 0.00005 = 1.00005 J.
    # C = 0.075 + 0.115 + 1.00005 = 1.19005.
    option = evaluate_option(make_edge(), CLOUD, make_target(), Weights())
    assert option.latency_s == pytest.approx(0.075)
    assert option.edge_energy_j == pytest.approx(0.115)
    assert option.target_energy_j == pytest.approx(1.00005)
    assert option.energy_j == pytest.approx(1.11505)
    assert option.cost == pytest.approx(1.19005)
    assert option.feasible and option.bottleneck_s == pytest.approx(0.04)
    assert option.target_id == "c"


def test_evaluate_cloud_via_peer_hand_computed() -> None:
    # The edge's uplink is 2 Mbit/s (50 kB frames: 0.2 s, two frame periods: the cloud direct
    # does not keep up); its local network 100 Mbit/s; the peer's uplink 50 Mbit/s.
    # Hop 1: min(100e6, peer's LAN 1e9) = 100e6 → 8·50 000 / 100e6 = 0.004 s.
    # Hop 2: min(peer uplink 50e6, cloud 1e9) = 50e6 → 8·50 000 / 50e6 = 0.008 s.
    # L = 0.004 + 0.005 (encode) + 0.01 (cloud) + 0.008 + 0.02 (rtt) = 0.047 s.
    # Edge: as for the cloud, 0.115 J. Target: the cloud's 1.00005 J plus the peer's radio for
    # receiving and sending: 2·1e-7·50 000 = 0.01 J → 1.01005 J. C = 0.047 + 0.115 + 1.01005.
    edge = make_edge(link_rate_bps=2e6, lan_rate_bps=100e6)
    peer = make_target("p1", "peer", profile=EDGE_PROFILE, uplink_bps=50e6)
    cloud = make_target()
    assert not evaluate_option(edge, CLOUD, cloud, Weights()).feasible
    option = evaluate_option(edge, "cloud-via:p1", cloud, Weights(), relay=peer)
    assert option.latency_s == pytest.approx(0.047)
    assert option.edge_energy_j == pytest.approx(0.115)
    assert option.target_energy_j == pytest.approx(1.01005)
    assert option.cost == pytest.approx(0.047 + 0.115 + 1.01005)
    assert option.feasible and option.bottleneck_s == pytest.approx(0.01)  # the cloud's compute
    assert option.target_id == "c" and option.relay_id == "p1"  # the cloud's capacity is used
    # The peer's uplink as the bottleneck: at 2 Mbit/s it is the 0.2 s stage.
    slow = evaluate_option(
        edge, "cloud-via:p1", cloud, Weights(), relay=dataclasses.replace(peer, uplink_bps=2e6)
    )
    assert not slow.feasible and slow.bottleneck_s == pytest.approx(0.2) and "peer uplink" in slow.reason


def test_cloud_via_peer_offered_only_with_a_local_network_and_a_measured_peer_uplink() -> None:
    cloud = make_target()
    peer = make_target("p1", "peer", profile=EDGE_PROFILE, uplink_bps=50e6)
    mute = make_target("p2", "peer", profile=EDGE_PROFILE)  # no uplink measured
    itself = make_target("e1", "peer", profile=EDGE_PROFILE, uplink_bps=50e6)
    lan_edge = make_edge(lan_rate_bps=100e6)
    names = [o.placement for o in options_for(lan_edge, [cloud, peer, mute, itself], Weights())]
    assert names == [LOCAL, CLOUD, "peer:p1", "peer:p2", "cloud-via:p1"]
    assert "cloud-via:p1" not in [o.placement for o in options_for(make_edge(), [cloud, peer], Weights())]
    no_relays = options_for(lan_edge, [cloud, peer], Weights(), relays=False)
    assert [o.placement for o in no_relays] == [LOCAL, CLOUD, "peer:p1"]
    assert [o.placement for o in options_for(lan_edge, [peer], Weights())] == [LOCAL, "peer:p1"]  # no cloud
    assert parse_placement("cloud-via:p1") == ("via", "p1")
    for bad in ("cloud-via:", "cloud-via:a/b"):
        with pytest.raises(PolicyError):
            parse_placement(bad)
    with pytest.raises(PolicyError):  # no relay given
        evaluate_option(lan_edge, "cloud-via:p1", cloud, Weights())
    with pytest.raises(PolicyError):  # the relay is another peer than the placement names
        evaluate_option(lan_edge, "cloud-via:p1", cloud, Weights(), relay=itself)
    with pytest.raises(PolicyError):  # a relay without a measured uplink
        evaluate_option(lan_edge, "cloud-via:p2", cloud, Weights(), relay=mute)
    with pytest.raises(PolicyError):  # through itself
        evaluate_option(lan_edge, "cloud-via:e1", cloud, Weights(), relay=itself)
    with pytest.raises(PolicyError):  # the target must be the cloud
        evaluate_option(lan_edge, "cloud-via:p1", peer, Weights(), relay=peer)
    with pytest.raises(PolicyError):
        make_target("p1", "peer", uplink_bps=0.0)


def test_a_link_drop_moves_the_edge_to_the_cloud_via_its_peer() -> None:
    # The camera's uplink falls from 100 to 1 Mbit/s (0.4 s a frame: a decisive change); its
    # peer (a laptop-class device that could fuse the frames at 0.05 s each, 40 W) has its own
    # 100 Mbit/s uplink. Before the drop the cloud direct is cheapest (no second hop); after it,
    # the cloud through the peer (the peer's radio, not its compute), neither local nor the
    # peer's fusion.
    laptop = toy_edge_profile(
        name="toy-laptop",
        p_active_w=40.0,
        p_idle_w=5.0,
        dvfs_levels=[{"frequency_hz": 2e9, "voltage_v": 1.0, "p_active_w": 40.0}],
        c_eff_f=1.75e-8,  # 1.75e-8·1²·2e9 = 35 W = 40 − 5
    )
    sched = Scheduler(stale_after_s=100.0)
    sched.update_target(make_target())
    peer = make_target(
        "p1",
        "peer",
        profile=laptop,
        load_fps=0.0,
        t_exec_s_per_frame=0.05,
        link_rate_bps=1e9,
        uplink_bps=100e6,
    )
    sched.update_target(peer)
    sched.update_edge(make_edge(link_rate_bps=100e6, lan_rate_bps=100e6, t_exec_local_s=0.2))
    assert sched.decide(100.0)["e1"].placement == CLOUD
    sched.update_edge(make_edge(link_rate_bps=1e6, lan_rate_bps=100e6, t_exec_local_s=0.2, unix_s=100.5))
    decision = sched.decide(100.5)["e1"]
    assert decision.placement == "cloud-via:p1", decision.reason
    assert decision.costs_by_option["cloud-via:p1"] < decision.costs_by_option["peer:p1"]


def test_low_battery_boosts_edge_energy_only() -> None:
    weights = Weights(alpha=1.0, beta=1.0, battery_beta_boost=4.0)
    low = make_edge(battery_pct=10.0)
    # Local: 0.05 + 4·0.18125 = 0.775.
    assert evaluate_option(low, LOCAL, None, weights).cost == pytest.approx(0.775)
    # Cloud: 0.075 + 1.00005 + 4·0.115 = 1.53505.
    assert evaluate_option(low, CLOUD, make_target(), weights).cost == pytest.approx(1.53505)
    # At 20 % the battery is not low (strictly below 20 boosts): 0.23125 again.
    assert evaluate_option(make_edge(battery_pct=20.0), LOCAL, None, weights).cost == pytest.approx(0.23125)


def test_alpha_beta_weighting() -> None:
    # α = 2, β = 0.5: 2·0.05 + 0.5·0.18125 = 0.1 + 0.090625 = 0.190625.
    option = evaluate_option(make_edge(), LOCAL, None, Weights(alpha=2.0, beta=0.5))
    assert option.cost == pytest.approx(0.190625)


def test_feasibility_reasons() -> None:
    # 30 fps → 33.3 ms period; 40 ms local compute misses it.
    local = evaluate_option(make_edge(fps_target=30.0), LOCAL, None, Weights())
    assert not local.feasible and "local compute" in local.reason
    # Uplink of 50 kB at 1 Mbit/s = 0.4 s > 0.1 s.
    slow_link = evaluate_option(make_edge(link_rate_bps=1e6), CLOUD, make_target(), Weights())
    assert not slow_link.feasible and "uplink" in slow_link.reason
    # Spare 100 − 95 = 5 fps < 10 fps.
    full = evaluate_option(make_edge(), CLOUD, make_target(load_fps=95.0), Weights())
    assert not full.feasible and "spare" in full.reason
    # Latency bound: cloud L = 75 ms > 60 ms.
    bounded = evaluate_option(make_edge(), CLOUD, make_target(), Weights(), max_latency_s=0.06)
    assert not bounded.feasible and "latency" in bounded.reason


def test_evaluate_option_rejects_mismatches() -> None:
    edge = make_edge()
    with pytest.raises(PolicyError):
        evaluate_option(edge, LOCAL, make_target(), Weights())
    with pytest.raises(PolicyError):
        evaluate_option(edge, CLOUD, None, Weights())
    with pytest.raises(PolicyError):
        evaluate_option(edge, "peer:p1", make_target("p2", "peer"), Weights())
    with pytest.raises(PolicyError):
        evaluate_option(edge, CLOUD, make_target("p1", "peer"), Weights())
    with pytest.raises(PolicyError):
        evaluate_option(edge, "peer:e1", make_target("e1", "peer"), Weights())
    with pytest.raises(PolicyError):
        evaluate_option(edge, "fog", None, Weights())
    assert parse_placement("peer:abc") == ("peer", "abc")
    with pytest.raises(PolicyError):
        parse_placement("peer:")


@pytest.mark.parametrize(
    "changes",
    [
        {"fps_target": 0.0},
        {"t_exec_local_s": -0.1},
        {"current_frequency_hz": 0.0},
        {"frame_bytes_offload": -1},
        {"link_rate_bps": 0.0},
        {"rtt_s": math.nan},
        {"battery_pct": 120.0},
        {"battery_pct": -1.0},
        {"edge_id": ""},
        {"edge_id": "a/b"},
        {"profile": "raspberry-pi-5"},
    ],
)
def test_edge_observation_rejects(changes: dict[str, object]) -> None:
    with pytest.raises(PolicyError):
        make_edge(**changes)


def test_other_inputs_rejected() -> None:
    with pytest.raises(PolicyError):
        make_target(kind="fog")
    with pytest.raises(PolicyError):
        make_target(capacity_fps=-1.0)
    with pytest.raises(PolicyError):
        Weights(beta=-1.0)
    with pytest.raises(PolicyError):
        Weights(battery_beta_boost=0.5)
    with pytest.raises(PolicyError):
        Scheduler(hysteresis=1.5)
    with pytest.raises(PolicyError):
        Scheduler(stale_after_s=0.0)
    with pytest.raises(PolicyError, match="one cloud"):
        assign([make_edge()], [make_target("c1"), make_target("c2")])
    with pytest.raises(PolicyError, match="duplicate edge_id"):
        assign([make_edge("e1"), make_edge("e1")], [make_target()])
    with pytest.raises(PolicyError, match="duplicate target_id"):
        assign([make_edge()], [make_target("p", "peer"), make_target("p", "peer")])


def test_options_skip_self_peer() -> None:
    options = options_for(make_edge("e1"), [make_target(), make_target("e1", "peer")], Weights())
    assert [o.placement for o in options] == [LOCAL, CLOUD]


# --- assignment -----------------------------------------------------------------------------


def random_case(rng: random.Random, n_edges: int, n_peers: int):
    edges = [
        make_edge(
            f"e{i}",
            fps_target=rng.choice([5.0, 10.0, 15.0]),
            t_exec_local_s=rng.uniform(0.01, 0.15),
            current_frequency_hz=rng.choice([0.5e9, 1.0e9, 2.0e9]),
            frame_bytes_offload=rng.uniform(5e3, 1e5),
            fragment_bytes_per_frame=rng.uniform(1e3, 3e4),
            link_rate_bps=rng.uniform(2e6, 5e7),
            rtt_s=rng.uniform(0.0, 0.05),
            battery_pct=rng.choice([None, 10.0, 80.0]),
        )
        for i in range(n_edges)
    ]
    targets = [
        make_target(
            "c",
            "cloud",
            capacity_fps=rng.uniform(0, 40),
            load_fps=rng.uniform(0, 10),
            t_exec_s_per_frame=rng.uniform(0.002, 0.02),
        )
    ]
    for j in range(n_peers):
        targets.append(
            make_target(
                f"p{j}",
                "peer",
                profile=EDGE_PROFILE,
                capacity_fps=rng.uniform(0, 25),
                load_fps=rng.uniform(0, 5),
                link_rate_bps=rng.uniform(5e6, 5e7),
                t_exec_s_per_frame=rng.uniform(0.01, 0.08),
            )
        )
    return edges, targets


def brute_force(edges, targets, weights, allowed=None):
    """Every combination of (local or feasible offload) that ``allowed(edges, combo)`` (if
    given) accepts; lexicographic (n infeasible, Σ cost)."""
    spare = {t.target_id: t.spare_fps for t in targets}
    per_edge = [
        [o for i, o in enumerate(options_for(e, targets, weights)) if i == 0 or o.feasible] for e in edges
    ]
    best = None
    for combo in itertools.product(*per_edge):
        used: dict[str, float] = {}
        for edge, option in zip(edges, combo, strict=True):
            if option.target_id is not None:
                used[option.target_id] = used.get(option.target_id, 0.0) + edge.fps_target
        if any(used[t] > spare[t] + 1e-9 for t in used):
            continue
        if allowed is not None and not allowed(edges, combo):
            continue
        key = (sum(not o.feasible for o in combo), sum(o.cost for o in combo))
        if best is None or key < best:
            best = key
    return best


def check_capacity(edges, targets, result) -> None:
    spare = {t.target_id: t.spare_fps for t in targets}
    used: dict[str, float] = {}
    for edge in edges:
        option = result[edge.edge_id]
        if option.target_id is not None:
            assert option.feasible, "an infeasible offload was chosen"
            used[option.target_id] = used.get(option.target_id, 0.0) + edge.fps_target
    for target_id, fps in used.items():
        assert fps <= spare[target_id] + 1e-9, (target_id, fps, spare[target_id])


def assign_and_check_against_brute_force(edges, targets, weights) -> dict:
    result = assign(edges, targets, weights)
    check_capacity(edges, targets, result)
    n_infeasible, total = brute_force(edges, targets, weights)
    assert sum(not o.feasible for o in result.values()) == n_infeasible
    assert sum(o.cost for o in result.values()) == pytest.approx(total, rel=1e-9, abs=1e-12)
    return result


def test_assign_matches_brute_force_on_random_cases() -> None:
    rng = random.Random(20240611)
    weights = Weights(alpha=2.0, beta=1.0)
    offloaded = 0
    for _ in range(60):
        edges, targets = random_case(rng, rng.randint(1, 5), rng.randint(0, 2))
        result = assign_and_check_against_brute_force(edges, targets, weights)
        offloaded += sum(o.target_id is not None for o in result.values())
    # The cases must exercise offloading, or the comparison proves little.
    assert offloaded > 20


def test_assign_matches_brute_force_with_cloud_via_peer_options() -> None:
    # The same comparison with local networks and peer uplinks, so that cloud-via:<peer> is
    # among the options (it uses the cloud's capacity).
    rng = random.Random(20261221)
    weights = Weights(alpha=2.0, beta=1.0)
    via = 0
    for _ in range(40):
        edges, targets = random_case(rng, rng.randint(1, 4), rng.randint(1, 2))
        # Slow uplinks (0.5-3 Mbit/s), fast local networks: the route through a peer matters.
        edges = [
            dataclasses.replace(e, link_rate_bps=rng.uniform(5e5, 3e6), lan_rate_bps=rng.uniform(5e7, 2e8))
            for e in edges
        ]
        targets = [
            dataclasses.replace(t, uplink_bps=rng.uniform(5e6, 1e8)) if t.kind == "peer" else t
            for t in targets
        ]
        result = assign_and_check_against_brute_force(edges, targets, weights)
        via += sum(o.placement.startswith("cloud-via:") for o in result.values())
    assert via > 5


def test_greedy_respects_capacity_and_is_near_exact() -> None:
    """Never better than the exact optimum (else the exact search is wrong), and near it: on 200
    random 6-edge cases (seed 7) the greedy found the optimum in 191, was at most 1.34 times
    its cost with as many edges keeping up, and left at most one edge more not keeping up."""
    rng = random.Random(7)
    weights = Weights()
    optimal, cases = 0, 100
    for _ in range(cases):
        edges, targets = random_case(rng, 6, 2)
        exact = assign(edges, targets, weights)
        greedy = assign(edges, targets, weights, exact_max_edges=0)
        check_capacity(edges, targets, greedy)
        key_exact = (sum(not o.feasible for o in exact.values()), sum(o.cost for o in exact.values()))
        key_greedy = (sum(not o.feasible for o in greedy.values()), sum(o.cost for o in greedy.values()))
        assert key_greedy >= (key_exact[0], key_exact[1] - 1e-9)
        assert key_greedy[0] <= key_exact[0] + 1
        if key_greedy[0] == key_exact[0]:
            assert key_greedy[1] <= 1.5 * key_exact[1]
            optimal += key_greedy[1] <= key_exact[1] * (1 + 1e-9)
    assert optimal >= 0.9 * cases, optimal
    # Beyond the exact limit the greedy runs and still respects capacity.
    edges, targets = random_case(rng, 20, 3)
    check_capacity(edges, targets, assign(edges, targets, weights))


def test_greedy_settles_the_most_regretful_edge_first() -> None:
    # Local cost for t_exec t (fragment uplink 0.01 s, radio 0.00125 J):
    #   L = 0.01 + t; E = 1·(0.1 − t) + 3t + 0.00125; C = 0.11125 + 3t.
    #   A (t = 0.045): 0.24625; B (t = 0.09): 0.38125.
    # Cloud on a 3 W target: L = 0.075, edge 0.115 J, target 3·0.01 + 1e-7·50 000 = 0.035 J:
    #   C = 0.225 for both. Regret of A = 0.02125, of B = 0.15625. Room for one edge only.
    a = make_edge("a", t_exec_local_s=0.045)
    b = make_edge("b", t_exec_local_s=0.09)
    cloud = make_target(profile=EDGE_PROFILE, load_fps=90.0)
    assert evaluate_option(a, LOCAL, None, Weights()).cost == pytest.approx(0.24625)
    assert evaluate_option(b, LOCAL, None, Weights()).cost == pytest.approx(0.38125)
    assert evaluate_option(a, CLOUD, cloud, Weights()).cost == pytest.approx(0.225)
    for exact_max_edges in (0, 8):
        result = assign([a, b], [cloud], exact_max_edges=exact_max_edges)
        assert (result["a"].placement, result["b"].placement) == (LOCAL, CLOUD)


def no_chains(edges, combo) -> bool:
    """No edge both offloads its frames and fuses another edge's (the edge ids of the peers)."""
    offloading = {e.edge_id for e, o in zip(edges, combo, strict=True) if o.target_id is not None}
    serving = {o.target_id for o in combo if o.placement.startswith(PEER_PREFIX)}
    return not offloading & serving


def test_assign_makes_no_offload_cycle_between_two_edges_that_are_each_others_peer() -> None:
    # Two slow edges (90 ms of a 100 ms frame period locally), each the other's peer with room
    # to spare and a fast local network: on their own both would hand their frames to the
    # other (a cycle: each fuses the other's frames instead of its own). One of them offloads,
    # the other fuses its own frames and the first one's.
    a = make_edge("a", t_exec_local_s=0.09)
    b = make_edge("b", t_exec_local_s=0.09)
    peers = [
        make_target(x, "peer", profile=EDGE_PROFILE, load_fps=0.0, t_exec_s_per_frame=0.03) for x in "ab"
    ]
    for edge, peer in ((a, peers[1]), (b, peers[0])):
        alone = assign([edge], peers)[edge.edge_id]
        assert alone.placement == f"{PEER_PREFIX}{peer.target_id}"
    for exact_max_edges in (0, 8):
        result = assign([a, b], peers, exact_max_edges=exact_max_edges)
        assert sorted(o.placement for o in result.values()) in (
            [LOCAL, f"{PEER_PREFIX}a"],
            [LOCAL, f"{PEER_PREFIX}b"],
        ), result
        assert no_chains([a, b], [result["a"], result["b"]])


def random_case_edges_as_peers(rng: random.Random):
    """A random case of 2-4 edges whose peers are edges with cameras of their own (ids shared)."""
    n = rng.randint(2, 4)
    edges, targets = random_case(rng, n, rng.randint(1, n))
    targets = [
        t if t.kind == "cloud" else dataclasses.replace(t, target_id=f"e{i}")
        for i, t in enumerate(targets, -1)
    ]
    return edges, targets


def test_assign_matches_brute_force_where_edges_are_peers_too() -> None:
    # Random cases whose peers are edges with cameras of their own (ids shared): the exact
    # assignment is the brute-force optimum over the combinations without chains or cycles,
    # and the greedy one has none either.
    rng = random.Random(20261225)
    weights = Weights(alpha=2.0, beta=1.0)
    served = 0
    for _ in range(60):
        edges, targets = random_case_edges_as_peers(rng)
        best = brute_force(edges, targets, weights, no_chains)
        result = assign(edges, targets, weights)
        combo = [result[e.edge_id] for e in edges]
        check_capacity(edges, targets, result)
        assert no_chains(edges, combo)
        assert sum(not o.feasible for o in combo) == best[0]
        assert sum(o.cost for o in combo) == pytest.approx(best[1], rel=1e-9, abs=1e-12)
        served += any(o.placement.startswith(PEER_PREFIX) for o in combo)
        greedy = assign(edges, targets, weights, exact_max_edges=0)
        check_capacity(edges, targets, greedy)
        assert no_chains(edges, [greedy[e.edge_id] for e in edges])
    assert served > 10, served  # the cases must exercise peers serving


def test_the_scheduler_solves_with_the_no_chains_rule_not_after_it() -> None:
    # Two slow edges (local: C = 0.38125, hand-computed in the greedy test above), each the
    # other's peer (C = 0.305), and a cloud on the edge's own profile whose C is 0.309 (the
    # three checked against evaluate_option below). Each on its own would take its peer; without
    # chains that leaves peer + local = 0.68625 or cloud + cloud = 0.618. Before, the Scheduler
    # solved without the rule and then sent the edge with the smaller saving back to local
    # (0.68625, 11 % dearer); assign() and the Scheduler now agree.
    a = make_edge("a", t_exec_local_s=0.09)
    b = make_edge("b", t_exec_local_s=0.09)
    targets = [
        make_target(x, "peer", profile=EDGE_PROFILE, load_fps=0.0, t_exec_s_per_frame=0.03) for x in "ab"
    ] + [make_target("c", "cloud", profile=EDGE_PROFILE, t_exec_s_per_frame=0.031)]
    assert evaluate_option(a, LOCAL, None, Weights()).cost == pytest.approx(0.38125)
    assert evaluate_option(a, f"{PEER_PREFIX}b", targets[1], Weights()).cost == pytest.approx(0.305)
    assert evaluate_option(a, CLOUD, targets[2], Weights()).cost == pytest.approx(0.309)
    s = Scheduler(stale_after_s=1000)
    for e in (a, b):
        s.update_edge(e)
    for t in targets:
        s.update_target(t)
    got = s.decide(100.0)
    assert {e: d.placement for e, d in got.items()} == {"a": CLOUD, "b": CLOUD}
    assert {e: o.placement for e, o in assign([a, b], targets).items()} == {"a": CLOUD, "b": CLOUD}


def test_the_schedulers_first_decision_matches_brute_force_where_edges_are_peers_too() -> None:
    # As the assign() test above, through the stateful Scheduler's first decision (no placement
    # held, so no gating): where the optimum keeps every edge up, its Σ C is the brute-force
    # optimum without chains or cycles, and there are never chains or cycles.
    rng = random.Random(20261226)
    weights = Weights(alpha=2.0, beta=1.0)
    compared = served = 0
    for _ in range(60):
        edges, targets = random_case_edges_as_peers(rng)
        s = Scheduler(weights, stale_after_s=1000)
        for e in edges:
            s.update_edge(e)
        for t in targets:
            s.update_target(t)
        got = s.decide(100.0)
        combo = [got[e.edge_id].option for e in edges]
        assert no_chains(edges, combo)
        best = brute_force(edges, targets, weights, no_chains)
        if best[0] == 0:
            compared += 1
            assert all(o.feasible for o in combo)
            assert sum(o.cost for o in combo) == pytest.approx(best[1], rel=1e-9, abs=1e-12)
        served += any(o.placement.startswith(PEER_PREFIX) for o in combo)
    assert compared > 20 and served > 10, (compared, served)


def test_capacity_limits_offloads() -> None:
    # Three identical 10 fps edges whose cloud option is far cheaper than local (local takes
    # 0.09 s of 0.1 s). The cloud has 100 − 80 = 20 fps spare: room for exactly two.
    edges = [make_edge(f"e{i}", t_exec_local_s=0.09) for i in range(3)]
    cloud = make_target(load_fps=80.0, profile=EDGE_PROFILE)
    local = evaluate_option(edges[0], LOCAL, None, Weights())
    remote = evaluate_option(edges[0], CLOUD, cloud, Weights())
    assert remote.cost < local.cost and remote.feasible
    result = assign(edges, [cloud])
    assert sorted(o.placement for o in result.values()) == [CLOUD, CLOUD, LOCAL]
    # With 30 fps spare all three go.
    result = assign(edges, [dataclasses.replace(cloud, load_fps=70.0)])
    assert [o.placement for o in result.values()] == [CLOUD] * 3


def test_infeasible_local_is_fallback_and_feasibility_comes_first() -> None:
    # At 30 fps (33.3 ms) local (40 ms) is infeasible; the cloud keeps up (uplink
    # 8·25 000 / 10e6 = 20 ms) even though it costs more.
    edge = make_edge(fps_target=30.0, frame_bytes_offload=25_000)
    assert (
        evaluate_option(edge, CLOUD, make_target(), Weights()).cost
        > evaluate_option(edge, LOCAL, None, Weights()).cost
    )
    result = assign([edge], [make_target()])
    assert result["e1"].placement == CLOUD and result["e1"].feasible
    # With no spare capacity, local is the (infeasible) fallback.
    result = assign([edge], [make_target(load_fps=100.0)])
    assert result["e1"].placement == LOCAL and not result["e1"].feasible
    assert assign([], [make_target()]) == {}


# --- the scheduler: hysteresis, dwell, staleness --------------------------------------------

HYST_EDGE = make_edge(t_exec_local_s=0.08, frame_bytes_offload=25_000)
HYST_PROFILE = toy_edge_profile(name="toy-peer")


def cloud_costing(cost: float, *, unix_s: float, **changes: object) -> TargetObservation:
    """A cloud whose option for HYST_EDGE costs ``cost``: cost is linear in its t_exec."""
    base = make_target(t_exec_s_per_frame=0.0, unix_s=unix_s, profile=HYST_PROFILE, **changes)
    c0 = evaluate_option(HYST_EDGE, CLOUD, base, Weights()).cost
    # d cost / d t_exec = α (latency) + β·P_active (target energy) = 1 + 3 = 4 per second.
    t_exec = (cost - c0) / (1.0 + HYST_PROFILE.p_active_w)
    assert t_exec >= 0, "requested cloud cost is below what the cloud can offer"
    target = dataclasses.replace(base, t_exec_s_per_frame=t_exec)
    assert evaluate_option(HYST_EDGE, CLOUD, target, Weights()).cost == pytest.approx(cost)
    return target


def test_hysteresis_no_flap_then_sustained_switch_then_backed_off_dwell() -> None:
    local_cost = evaluate_option(HYST_EDGE, LOCAL, None, Weights()).cost
    # No smoothing here: the costs given are the costs decided on (smoothing is tested below).
    sched = Scheduler(stale_after_s=100.0, smoothing_tau_s=0.0, sustain_s=1.0)
    sched.update_edge(HYST_EDGE)
    sched.update_target(cloud_costing(0.8 * local_cost, unix_s=100.0))
    first = sched.decide(100.0)["e1"]
    assert first.placement == CLOUD and first.changed and first.dvfs is None
    assert first.costs_by_option == {
        LOCAL: pytest.approx(local_cost),
        CLOUD: pytest.approx(0.8 * local_cost),
    }

    # Cloud cost wiggles; local is at most 1 − 1/1.15 = 13 % cheaper: no flap, dwell long past.
    for now, factor in [(103.0, 1.1), (104.0, 0.95), (106.0, 1.15), (108.0, 0.9), (110.0, 1.12)]:
        sched.update_target(cloud_costing(factor * local_cost, unix_s=now))
        decision = sched.decide(now)["e1"]
        assert decision.placement == CLOUD and not decision.changed, (now, factor, decision.reason)
        assert decision.held_since_s == 100.0
    assert "not more than 15% cheaper" in decision.reason

    # Cloud 1.3× local: local is 1 − 1/1.3 = 23 % cheaper, but only just seen: held ...
    sched.update_target(cloud_costing(1.3 * local_cost, unix_s=112.0))
    held = sched.decide(112.0)["e1"]
    assert held.placement == CLOUD and "not sustained" in held.reason
    # ... and after sustain_s = 1 s of the same advantage, switched.
    sched.update_target(cloud_costing(1.3 * local_cost, unix_s=113.0))
    switched = sched.decide(113.0)["e1"]
    assert switched.placement == LOCAL and switched.changed and "cheaper" in switched.reason
    assert switched.dvfs is not None and switched.held_since_s == 113.0
    assert sched.dwell_s("e1") == 2.0  # a first switch: the dwell is min_dwell_s

    # The cloud becomes much cheaper 0.5 s later: local is held (dwell 2 s not reached) ...
    sched.update_target(cloud_costing(0.5 * local_cost, unix_s=113.5))
    held = sched.decide(113.5)["e1"]
    assert held.placement == LOCAL and not held.changed and "dwell" in held.reason
    # ... and once 2 s have passed (the advantage lasted 1.5 s), it switches back ...
    sched.update_target(cloud_costing(0.5 * local_cost, unix_s=115.0))
    back = sched.decide(115.0)["e1"]
    assert back.placement == CLOUD and back.changed
    # ... which is a switch-back within the flap window: the dwell doubles to 4 s.
    assert sched.dwell_s("e1") == 4.0 and sched.switch_backs == 1
    for now in (116.0, 117.0, 118.5):
        sched.update_target(cloud_costing(1.3 * local_cost, unix_s=now))
        d = sched.decide(now)["e1"]
        assert d.placement == CLOUD and "dwell" in d.reason, (now, d.reason)
    sched.update_target(cloud_costing(1.3 * local_cost, unix_s=119.0))
    assert sched.decide(119.0)["e1"].placement == LOCAL
    assert sched.dwell_s("e1") == 8.0 and sched.switches == 3


def test_infeasible_current_switches_at_once() -> None:
    local_cost = evaluate_option(HYST_EDGE, LOCAL, None, Weights()).cost
    sched = Scheduler(stale_after_s=100.0, min_dwell_s=10.0)
    sched.update_edge(HYST_EDGE)
    sched.update_target(cloud_costing(0.5 * local_cost, unix_s=100.0))
    assert sched.decide(100.0)["e1"].placement == CLOUD
    # 0.1 s later the cloud is full: within the dwell time, but infeasible → local at once,
    # even though the cloud would still be cheaper.
    sched.update_target(cloud_costing(0.5 * local_cost, unix_s=100.1, load_fps=100.0))
    decision = sched.decide(100.1)["e1"]
    assert decision.placement == LOCAL and decision.changed
    assert "infeasible" in decision.reason


def test_stale_observations_dropped() -> None:
    local_cost = evaluate_option(HYST_EDGE, LOCAL, None, Weights()).cost
    sched = Scheduler(stale_after_s=5.0, min_dwell_s=10.0)
    sched.update_edge(HYST_EDGE)  # unix_s 100
    sched.update_target(cloud_costing(0.5 * local_cost, unix_s=100.0))
    assert sched.decide(101.0)["e1"].placement == CLOUD
    # The edge keeps reporting, the cloud goes quiet: at 106 its report is 6 s old → dropped,
    # the edge leaves it at once despite the dwell time.
    sched.update_edge(dataclasses.replace(HYST_EDGE, unix_s=105.5))
    decision = sched.decide(106.0)["e1"]
    assert sched.targets == {}
    assert decision.placement == LOCAL and "gone" in decision.reason
    # An older edge report does not replace a newer one.
    assert not sched.update_edge(dataclasses.replace(HYST_EDGE, unix_s=90.0))
    assert sched.edges["e1"].unix_s == 105.5
    # The edge goes quiet too: no decision for it, and its history is forgotten.
    assert sched.decide(111.0) == {}
    assert sched.edges == {} and sched.current_placement("e1") is None


def test_scheduler_capacity_across_edges_and_peers() -> None:
    # Two edges, a peer with room for one 10 fps edge and a full cloud: one edge goes to the
    # peer, the other stays local (the peer's option is cheaper than local for both).
    sched = Scheduler(stale_after_s=100.0)
    for i in range(2):
        sched.update_edge(make_edge(f"e{i}", t_exec_local_s=0.09))
    sched.update_target(make_target("c", load_fps=100.0))
    sched.update_target(
        make_target(
            "p1", "peer", profile=EDGE_PROFILE, capacity_fps=15.0, load_fps=0.0, t_exec_s_per_frame=0.02
        )
    )
    decisions = sched.decide(100.0)
    assert sorted(d.placement for d in decisions.values()) == [LOCAL, "peer:p1"]
    assert set(decisions["e0"].costs_by_option) == {LOCAL, CLOUD, "peer:p1"}


def test_scheduler_uses_freshest_cloud() -> None:
    sched = Scheduler(stale_after_s=100.0)
    sched.update_edge(make_edge(fps_target=30.0, frame_bytes_offload=25_000))  # local infeasible
    sched.update_target(make_target("old-cloud", unix_s=90.0))
    sched.update_target(make_target("new-cloud", unix_s=99.0))
    decision = sched.decide(100.0)["e1"]
    assert decision.placement == CLOUD and decision.option.target_id == "new-cloud"


# --- peers, overload, and the local network ---------------------------------------------------


def test_peer_over_the_lan_when_the_uplink_is_slow() -> None:
    # 50 kB frames over a 2 Mbit/s uplink take 0.2 s > 0.1 s period; over a 100 Mbit/s LAN 4 ms.
    edge = make_edge(link_rate_bps=2e6, lan_rate_bps=100e6, t_exec_local_s=0.2)
    peer = make_target("p1", kind="peer", link_rate_bps=1e9, load_fps=0.0)
    cloud = make_target()
    assert not evaluate_option(edge, CLOUD, cloud, Weights()).feasible
    opt = evaluate_option(edge, "peer:p1", peer, Weights())
    assert opt.feasible and opt.bottleneck_s == pytest.approx(0.01)  # the peer's compute
    assert Scheduler().decide(100.0) == {}
    sched = Scheduler(stale_after_s=100.0)
    sched.update_edge(edge)
    sched.update_target(cloud)
    sched.update_target(peer)
    assert sched.decide(100.0)["e1"].placement == "peer:p1"


def test_a_serving_peer_fuses_its_own_frames_locally() -> None:
    # e1 and e2 would each offload to the other; the one that serves stays local.
    sched = Scheduler(stale_after_s=100.0)
    for eid, other in (("e1", "e2"), ("e2", "e1")):
        sched.update_edge(make_edge(eid, t_exec_local_s=0.09))
        sched.update_target(make_target(eid, kind="peer", load_fps=0.0, t_exec_s_per_frame=0.001))
        del other
    decisions = sched.decide(100.0)
    placements = {e: d.placement for e, d in decisions.items()}
    served = {p[len("peer:") :] for p in placements.values() if p.startswith("peer:")}
    assert served, placements
    assert all(placements[s] == LOCAL for s in served), placements


def test_when_nothing_keeps_up_the_least_overloaded_option_is_taken() -> None:
    # Local takes 0.5 s per 0.1 s frame; the cloud's uplink 0.2 s: both infeasible, the cloud
    # is closer to keeping up (2 periods against 5).
    edge = make_edge(t_exec_local_s=0.5, link_rate_bps=2e6)
    sched = Scheduler(stale_after_s=100.0)
    sched.update_edge(edge)
    sched.update_target(make_target())
    d = sched.decide(100.0)["e1"]
    assert d.placement == CLOUD and not d.option.feasible
    # A cloud without spare capacity is still refused, overloaded or not.
    sched2 = Scheduler(stale_after_s=100.0)
    sched2.update_edge(edge)
    sched2.update_target(make_target(load_fps=100.0))
    assert sched2.decide(100.0)["e1"].placement == LOCAL


def test_overloaded_target_taken_only_when_closer_to_keeping_up() -> None:
    # Local needs 0.6 s per 0.1 s frame. The cloud has 4 fps spare of the 10 needed: it delivers
    # a frame per 0.25 s, closer than local; with 1 fps spare (1 s per frame) local stays.
    edge = make_edge(t_exec_local_s=0.6)
    for load_fps, expect in ((96.0, CLOUD), (99.0, LOCAL), (100.0, LOCAL)):
        sched = Scheduler(stale_after_s=100.0)
        sched.update_edge(edge)
        sched.update_target(make_target(load_fps=load_fps))
        assert sched.decide(100.0)["e1"].placement == expect, load_fps


def test_an_overloaded_target_stays_with_the_edge_that_holds_it() -> None:
    # Nothing keeps up (local 0.6 s per 0.1 s frame); the cloud has room for one edge's
    # overloaded stream (4 fps spare). e2 reports first and takes it; when e1 reports (the
    # start-up order of a 4-edge run), the held session is kept: e1 reports later, not worse, so
    # handing it the cloud would only close a session just opened (seen: cloud, then local 0.46 s
    # later, in a 4-edge live run).
    sched = Scheduler(stale_after_s=100.0)
    sched.update_target(make_target(load_fps=96.0))
    sched.update_edge(make_edge("e2", t_exec_local_s=0.6))
    assert sched.decide(100.0)["e2"].placement == CLOUD
    sched.update_edge(make_edge("e1", t_exec_local_s=0.6))
    d = sched.decide(100.3)
    assert (d["e1"].placement, d["e2"].placement) == (LOCAL, CLOUD)


# --- synthetic telemetry sequences: noise around a tie, step changes ----------------------------


def _tie_cloud_t_exec_s(edge: EdgeObservation, target: TargetObservation) -> float:
    """The cloud execution time at which offloading ``edge`` costs exactly what local does
    (cost is linear in the target's t_exec: slope α + β·P_active of the target)."""
    local = evaluate_option(edge, LOCAL, None, Weights()).cost
    at0 = evaluate_option(edge, CLOUD, dataclasses.replace(target, t_exec_s_per_frame=0.0), Weights()).cost
    return (local - at0) / (1.0 + target.profile.p_active_w)


def _simulate(
    sched: Scheduler,
    seconds: float,
    *,
    seed: int,
    noise: float,
    link_bps: Callable[[float], float] = lambda t: 100e6,
    cloud_until_s: float = math.inf,
    self_load: float = 0.1,
) -> list[tuple[float, str]]:
    """Drive ``sched`` with 1 Hz telemetry of one edge and one cloud whose measured times are
    log-normally noisy (σ = ``noise``) around a tie, the node that runs the edge's frames
    measuring ``self_load`` slower (its own load). Decisions every 0.5 s; returns the
    placements decided, as (time, placement) for each change."""
    rng = random.Random(seed)
    edge0 = make_edge(t_exec_local_s=0.06, frame_bytes_offload=50_000)
    cloud0 = make_target(load_fps=0.0)
    t_tie = _tie_cloud_t_exec_s(edge0, cloud0)
    assert 0.0 < t_tie < 0.09
    placement = None
    changes: list[tuple[float, str]] = []
    t = 100.0
    while t < 100.0 + seconds:
        if abs(t - round(t)) < 1e-9:  # a telemetry sample from each node every second
            busy_local = 1.0 + (self_load if placement == LOCAL else 0.0)
            busy_cloud = 1.0 + (self_load if placement == CLOUD else 0.0)
            sched.update_edge(
                dataclasses.replace(
                    edge0,
                    t_exec_local_s=0.06 * busy_local * rng.lognormvariate(0.0, noise),
                    link_rate_bps=link_bps(t - 100.0) * rng.lognormvariate(0.0, noise / 3),
                    unix_s=t,
                )
            )
            if t - 100.0 < cloud_until_s:
                sched.update_target(
                    dataclasses.replace(
                        cloud0,
                        t_exec_s_per_frame=t_tie * busy_cloud * rng.lognormvariate(0.0, noise),
                        unix_s=t,
                    )
                )
            elif t - 100.0 - cloud_until_s < 0.5:
                sched.remove_target(cloud0.target_id)  # its liveliness token went away
        d = sched.decide(t)["e1"]
        if d.placement != placement:
            changes.append((t - 100.0, d.placement))
            placement = d.placement
        t = round(t + 0.5, 6)
    return changes


@pytest.mark.parametrize("seed", range(5))
def test_noise_around_a_tie_does_not_flap(seed: int) -> None:
    # Measured times swing ±30 % (σ of the log) every second around a cost tie, and the node in
    # use measures 10 % slower: five minutes of that must not move the edge more than twice.
    changes = _simulate(Scheduler(stale_after_s=5.0), 300.0, seed=seed, noise=0.3)
    assert len(changes) - 1 <= 2, changes


def test_a_link_drop_is_acted_on_within_a_second_once() -> None:
    # The edge offloads (the cloud clearly cheaper) until its link falls from 100 to 2 Mbit/s at
    # t = 60.25 s: 50 kB frames then take 0.2 s on the uplink, two frame periods. The next
    # telemetry (t = 61) shows it and the decision at 61 moves the edge to local, once.
    sched = Scheduler(stale_after_s=5.0)
    with_noise = dict(seed=1, noise=0.15, self_load=0.0)
    changes = _simulate(sched, 120.0, link_bps=lambda t: 100e6 if t < 60.25 else 2e6, **with_noise)
    assert changes[-1][1] == LOCAL and changes[-1][0] - 60.25 <= 1.0, changes
    assert [p for _, p in changes if _ >= 60.25] == [LOCAL], changes


def test_the_cloud_going_away_is_acted_on_at_once() -> None:
    sched = Scheduler(stale_after_s=5.0)
    changes = _simulate(
        sched, 60.0, link_bps=lambda t: 100e6, cloud_until_s=30.0, seed=2, noise=0.15, self_load=0.0
    )
    gone = [c for c in changes if c[0] >= 30.0]
    assert gone == [(30.0, LOCAL)] or (gone and gone[0][1] == LOCAL and gone[0][0] - 30.0 <= 0.5), changes
    assert len(gone) == 1, changes


def test_smoothing_averages_noise_and_follows_a_step_at_once() -> None:
    sched = Scheduler(stale_after_s=100.0, smoothing_tau_s=2.0, step_ratio=3.0)
    sched.update_edge(make_edge(t_exec_local_s=0.10, unix_s=100.0))
    sched.update_edge(make_edge(t_exec_local_s=0.20, unix_s=101.0))
    # EWMA weight 1 − e^(−1/2) = 0.3935: 0.10 + 0.3935·0.10 = 0.1393 s.
    assert sched.edges["e1"].t_exec_local_s == pytest.approx(0.10 + (1 - math.exp(-0.5)) * 0.10)
    # A 50× drop of the link rate is a step, not noise: taken as is.
    sched.update_edge(make_edge(t_exec_local_s=0.14, link_rate_bps=0.2e6, unix_s=102.0))
    assert sched.edges["e1"].link_rate_bps == 0.2e6
    with pytest.raises(PolicyError, match="step_ratio"):
        Scheduler(step_ratio=1.0)
    with pytest.raises(PolicyError, match="max_dwell_s"):
        Scheduler(min_dwell_s=5.0, max_dwell_s=1.0)


def test_scheduler_service_forgets_a_node_whose_liveliness_goes() -> None:
    import zenoh

    from proto import Keys
    from services.config import Settings
    from services.scheduler_service import SchedulerNode

    class Sample:
        def __init__(self, key: str, kind: zenoh.SampleKind) -> None:
            self.key_expr, self.kind = key, kind

    node = SchedulerNode(Settings())
    node.policy.update_target(make_target("cloud"))
    node.policy.update_edge(make_edge("e1"))
    keys = Keys(node.settings.site)
    node._on_liveliness(Sample(keys.alive("cloud"), zenoh.SampleKind.PUT))  # a node coming up
    assert "cloud" in node.policy.targets and not node._decide_now.is_set()
    node._on_liveliness(Sample(keys.alive("cloud"), zenoh.SampleKind.DELETE))
    # Forgotten at once, and a decision is due now (made by the decision thread, not Zenoh's).
    assert node.policy.targets == {} and node._decide_now.is_set() and node.nodes_lost == 1
    assert node.policy.decide(100.0)["e1"].placement == LOCAL


def test_scheduler_service_decides_at_once_for_a_new_edge() -> None:
    """A new edge waits for its first decision (services.edge): its first telemetry makes one
    due now; later telemetry, and that of a camera with nothing left, does not, unless its
    measured link rate stepped (by the policy's step ratio, 3)."""
    import zenoh

    from proto import Telemetry, encode
    from services.config import Settings
    from services.scheduler_service import SchedulerNode

    class Sample:
        def __init__(self, tel: Telemetry) -> None:
            self.key_expr = _tel_key(tel)
            self.payload = zenoh.ZBytes(encode(tel))

    def tel(node: str, frames_left: int, link_bps: float = 10e6, lan_bps: float | None = None) -> Telemetry:
        return Telemetry(
            node_id=node,
            role="edge",
            profile="jetson-orin-nano",
            unix_s=100.0 + 50 - frames_left,
            cpu_load=0.5,
            queue_depth=0,
            frames_behind=0,
            exec_ms={"frame": 40.0},
            link_rate_bps=link_bps,
            lan_rate_bps=lan_bps,
            bytes_sent=0,
            frames_done=2,
            fps_target=10.0,
            frames_left=frames_left,
        )

    node = SchedulerNode(Settings())
    node._on_telemetry(Sample(tel("e1", 50)))
    assert "e1" in node.policy.edges and node._decide_now.is_set()
    node._decide_now.clear()
    node._on_telemetry(Sample(tel("e1", 49)))  # known: the periodic round decides
    assert not node._decide_now.is_set()
    node._on_telemetry(Sample(tel("e1", 48, link_bps=5e6, lan_bps=100e6)))  # 2x: noise, not a step
    assert not node._decide_now.is_set()
    node._on_telemetry(Sample(tel("e1", 47, link_bps=1.5e6, lan_bps=100e6)))  # 100 -> 2 Mbit/s-like
    assert node._decide_now.is_set()
    assert node.policy.edges["e1"].link_rate_bps == 1.5e6  # taken at once, unsmoothed
    node._decide_now.clear()
    node._on_telemetry(Sample(tel("e1", 46, link_bps=1.5e6, lan_bps=20e6)))  # the local network
    assert node._decide_now.is_set()
    node._decide_now.clear()
    node._on_telemetry(Sample(tel("idle", 0)))  # a peer with no camera: nothing to place
    assert not node._decide_now.is_set() and "idle" not in node.policy.edges


def test_telemetry_is_retimed_to_the_schedulers_clock_so_an_edge_whose_clock_is_off_is_placed(
    caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Edges on other hosts whose clocks are an hour behind and ahead: stamped by their own
    clocks, their telemetry would be older (newer) than ``stale_after_s`` by ours and never
    count. The scheduler maps each stamp onto its own clock with the node's offset (the smallest
    arrival - stamp of its last samples), names the offset once in its log and in its status,
    and decides for both. A backlog that arrives at once keeps the spacing it was measured with
    (so its smoothing weights) and counts as old; a clock stepped forward is followed at once."""
    from types import SimpleNamespace

    import zenoh

    import services.scheduler_service as service
    from proto import encode
    from services.config import Settings
    from services.scheduler_service import SchedulerNode

    class Sample:
        def __init__(self, tel: Telemetry) -> None:
            self.key_expr = _tel_key(tel)
            self.payload = zenoh.ZBytes(encode(tel))

    now = [1_000_000.0]
    real = service.time

    class Clock(SimpleNamespace):
        def __getattr__(self, name: str) -> object:
            return getattr(real, name)  # all but time() as they are

    monkeypatch.setattr(service, "time", Clock(time=lambda: now[0]))  # the service's clock only
    node = SchedulerNode(Settings())

    def send(edge_id: str, stamp_s: float) -> None:
        tel = _edge_telemetry(node_id=edge_id, unix_s=stamp_s, fps_target=10.0, frames_left=50)
        node._on_telemetry(Sample(tel))

    t0 = now[0]
    for k in range(3):  # on time, one a second
        now[0] = t0 + k
        send("behind", t0 + k - 3600.0)
        send("ahead", t0 + k + 3600.0)
    assert node.policy.edges["behind"].unix_s == pytest.approx(t0 + 2)
    assert node.policy.edges["ahead"].unix_s == pytest.approx(t0 + 2)
    assert set(node.policy.decide(t0 + 2)) == {"behind", "ahead"}
    times = []
    now[0] = t0 + 6  # three samples held up on the way arrive together
    for k in range(3, 6):
        send("behind", t0 + k - 3600.0)
        times.append(node.policy.edges["behind"].unix_s)
    assert times == pytest.approx([t0 + 3, t0 + 4, t0 + 5])  # when they were measured
    offsets = node.stats()["telemetry_clock_offset_s"]
    assert offsets == pytest.approx({"behind": 3600.0, "ahead": -3600.0})
    warned = [r.getMessage() for r in caplog.records if "clock is" in r.getMessage()]
    assert len(warned) == 2 and "behind" in warned[0] and "ahead of" in warned[1], warned
    now[0] = t0 + 7
    send("behind", t0 + 7 - 3590.0)  # its clock stepped 10 s forward
    assert node.policy.edges["behind"].unix_s == pytest.approx(t0 + 7)
    assert node.stats()["telemetry_clock_offset_s"]["behind"] == pytest.approx(3590.0)
    now[0] = t0 + 8
    send("behind", t0 + 8 - 3620.0)  # and 30 s back (or it restarted): followed at once too
    assert node.policy.edges["behind"].unix_s == pytest.approx(t0 + 8)
    assert node.stats()["telemetry_clock_offset_s"]["behind"] == pytest.approx(3620.0)
    # A lost node is forgotten with its clock: warned about again if it comes back off.
    node._on_liveliness(SimpleNamespace(kind=zenoh.SampleKind.DELETE, key_expr=node.keys.alive("behind")))
    assert "behind" not in node.stats()["telemetry_clock_offset_s"]
    node._on_liveliness(SimpleNamespace(kind=zenoh.SampleKind.PUT, key_expr=node.keys.alive("behind")))
    send("behind", t0 + 8 - 3620.0)
    assert len([r for r in caplog.records if "clock is" in r.getMessage()]) == 3


def test_eight_overloaded_edges_sharing_a_small_cloud_and_peers_do_not_flap() -> None:
    # The overload regime of the 8-edge test: nothing keeps up (local 1.1 s per 0.1 s frame),
    # the cloud slows with every edge on it (0.11 s × (1 + 0.3·n)) and has room for less than
    # one 10 fps edge, every edge is a peer whose spare rate flips with its own placement, and
    # every time is noisy. Five minutes must cost a handful of switches, not hundreds.
    rng = random.Random(0)
    sched = Scheduler(stale_after_s=5.0)
    ids = [f"e{i}" for i in range(8)]
    placement: dict[str, str | None] = dict.fromkeys(ids)
    changes = 0
    t = 100.0
    while t < 400.0:
        if abs(t - round(t)) < 1e-9:
            on_cloud = sum(1 for p in placement.values() if p == CLOUD)
            cloud_s = 0.11 * (1 + 0.3 * on_cloud) * rng.lognormvariate(0.0, 0.3)
            sched.update_target(
                make_target("c", capacity_fps=1 / cloud_s, load_fps=0.0, t_exec_s_per_frame=cloud_s, unix_s=t)
            )
            for e in ids:
                local_s = 1.1 * rng.lognormvariate(0.0, 0.2)
                sched.update_edge(make_edge(e, t_exec_local_s=local_s, unix_s=t))
                own = 10.0 if placement[e] == LOCAL else 0.0
                peer = make_target(
                    e, "peer", profile=EDGE_PROFILE, capacity_fps=1 / local_s, load_fps=own, unix_s=t
                )
                sched.update_target(dataclasses.replace(peer, t_exec_s_per_frame=local_s))
        for e, d in sched.decide(t).items():
            changes += placement[e] is not None and d.placement != placement[e]
            placement[e] = d.placement
        t = round(t + 0.5, 6)
    assert changes <= 16, changes  # the policy before smoothing and back-off: 843


def test_a_camera_edge_offers_as_a_peer_only_what_its_own_camera_leaves() -> None:
    """A peer that serves fuses its own frames itself, so its own camera's rate is counted
    against its capacity whatever its placement now (offloading too), and a live camera's
    always; an idle peer (no frames left) offers all of it."""
    from scheduler.profiles import load_profile
    from services.scheduler_service import SchedulerNode

    prof = load_profile("laptop-cpu")

    def tel(placement: str, frames_left: int | None, frame_ms: float) -> Telemetry:
        return _edge_telemetry(
            exec_ms={"frame": frame_ms}, fps_target=30.0, frames_left=frames_left, placement=placement
        )

    slow = SchedulerNode._peer_obs(tel("cloud", 100, 244.0), prof)  # offloads: cannot keep up
    assert slow.spare_fps == 0.0
    fast = SchedulerNode._peer_obs(tel("cloud", 100, 10.0), prof)
    assert fast.spare_fps == pytest.approx(100.0 - 30.0)
    assert SchedulerNode._peer_obs(tel("local", None, 10.0), prof).spare_fps == pytest.approx(70.0)
    assert SchedulerNode._peer_obs(tel("local", 0, 10.0), prof).spare_fps == pytest.approx(100.0)


def test_unmeasured_targets_are_priced_for_the_edges_frame_size_as_soon_as_an_edge_reports() -> None:
    """two-edges-one-idle-peer: an idle peer and the cloud report before the cameras do and have
    measured nothing. Priced for 320x240 frames (60 ms) the peer has 16.7 fps for two 10 fps
    cameras; priced for the cameras' 160x120 frames it has 31, and both cameras go to it. The
    price is replaced when the first camera reports (not smoothed in over seconds), and a
    measured target's is left alone."""
    from types import SimpleNamespace

    from proto import Telemetry, encode
    from scheduler.profiles import load_profile
    from services.config import Settings
    from services.scheduler_service import BENCH_FRAME_S, SchedulerNode, _prior_frame_s

    node = SchedulerNode(Settings())
    t0 = 1000.0

    def report(node_id: str, role: str, profile: str, unix_s: float, **kw: object) -> None:
        tel = Telemetry(
            node_id=node_id,
            role=role,  # type: ignore[arg-type]
            profile=profile,
            unix_s=unix_s,
            cpu_load=0.1,
            queue_depth=0,
            frames_behind=0,
            bytes_sent=0,
            frames_done=0,
            fps_target=10.0,
            **kw,  # type: ignore[arg-type]
        )
        payload = encode(tel, limits=node.limits)
        node._on_telemetry(
            SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: payload), key_expr=_tel_key(tel))
        )

    report("edge2", "edge", "bench-host", t0, exec_ms={}, frames_left=0, link_rate_bps=100e6, frame_px=19200)
    report("cloud", "cloud", "cloud-gpu-server", t0, exec_ms={})
    assert node.policy.targets["edge2"].t_exec_s_per_frame == pytest.approx(BENCH_FRAME_S)
    cloud_before = node.policy.targets["cloud"].t_exec_s_per_frame
    for i, eid in enumerate(("edge0", "edge1")):
        report(
            eid,
            "edge",
            "raspberry-pi-5",
            t0 + 0.1 * (i + 1),
            exec_ms={},
            frames_left=80,
            link_rate_bps=2e6,
            lan_rate_bps=100e6,
            frame_px=160 * 120,
        )
    small = _prior_frame_s(load_profile("bench-host"), 160 * 120)
    assert small == pytest.approx(BENCH_FRAME_S * 0.25**0.45)
    peer = node.policy.targets["edge2"]
    assert peer.t_exec_s_per_frame == pytest.approx(small)
    assert peer.spare_fps > 20.0
    assert node.policy.targets["cloud"].t_exec_s_per_frame < cloud_before
    decisions = node.policy.decide(t0 + 0.5)
    assert {e: d.placement for e, d in decisions.items()} == {"edge0": "peer:edge2", "edge1": "peer:edge2"}
    # A target that has measured its frames keeps its measurement whatever the edges send.
    report("edge2", "edge", "bench-host", t0 + 1.0, exec_ms={"frame": 40.0}, frames_left=0, frame_px=19200)
    report("edge3", "edge", "raspberry-pi-5", t0 + 1.1, exec_ms={}, frames_left=80, frame_px=640 * 480)
    assert node.policy.targets["edge2"].t_exec_s_per_frame == pytest.approx(0.04, rel=0.3)
    assert node.policy.targets["cloud"].t_exec_s_per_frame == pytest.approx(
        cloud_before
    )  # 640x480: as 320x240


def test_is_step_is_a_ratio_either_way_and_never_on_a_missing_value() -> None:
    from scheduler.policy import is_step

    assert is_step(100e6, 2e6, 3.0) and is_step(2e6, 100e6, 3.0)
    assert is_step(3.0, 1.0, 3.0) and is_step(1.0, 3.0, 3.0)  # the boundary counts
    assert not is_step(1.0, 2.9, 3.0) and not is_step(2.9, 1.0, 3.0)
    assert not is_step(None, 1.0, 3.0) and not is_step(1.0, None, 3.0) and not is_step(0.0, 5.0, 3.0)


def _cloud_at(capacity_fps: float, t: float, load_fps: float = 0.0) -> TargetObservation:
    return make_target(
        "c", "cloud", profile=EDGE_PROFILE, capacity_fps=capacity_fps, load_fps=load_fps, unix_s=t
    )


def test_an_offload_whose_target_is_just_short_of_capacity_is_held_within_the_band() -> None:
    """The held placement counts as keeping up while its target has 1/(1 + h) of the rate spare:
    the capacity constraint of the assignment must grant it that band too, else the edge leaves
    at once, with no dwell (and flaps with the target's noisy capacity)."""
    s = Scheduler(stale_after_s=1000, smoothing_tau_s=0.0)
    s.update_edge(make_edge("X", t_exec_local_s=0.09, frame_bytes_offload=5000, unix_s=100.0))
    s.update_target(_cloud_at(100.0, 100.0))
    assert s.decide(100.0)["X"].placement == "cloud"  # 10 fps needed; local dearer
    for t, spare in ((200.0, 9.5), (201.0, 9.5), (300.0, 8.8)):  # 9.5 within 1/1.15 of 10
        s.update_edge(make_edge("X", t_exec_local_s=0.09, frame_bytes_offload=5000, unix_s=t))
        s.update_target(_cloud_at(100.0, t, load_fps=100.0 - spare))
        assert s.decide(t)["X"].placement == "cloud", (t, spare)
    s.update_edge(make_edge("X", t_exec_local_s=0.09, frame_bytes_offload=5000, unix_s=400.0))
    s.update_target(_cloud_at(100.0, 400.0, load_fps=100.0 - 8.0))  # past the band: it leaves
    assert s.decide(400.0)["X"].placement == "local"
    # Noise inside the band moves nothing: the cloud's capacity around 10.3 fps (σ 5 %).
    rng = random.Random(1)
    s = Scheduler(stale_after_s=5.0)
    placements = []
    for i in range(300):
        s.update_edge(make_edge("X", t_exec_local_s=0.09, frame_bytes_offload=5000, unix_s=100.0 + i))
        s.update_target(_cloud_at(10.3 * rng.lognormvariate(0, 0.05), 100.0 + i))
        placements.append(s.decide(100.0 + i)["X"].placement)
    assert set(placements) == {"cloud"} and s.switch_backs == 0


def test_an_edge_kept_off_a_chain_does_not_overfill_its_old_target() -> None:
    """X holds the cloud (10 fps spare); the solver gives it peer:Q and the cloud to Z, and Q
    offloads to R: a chain, so X keeps its old option only if the cloud still has room, which Z
    took. X falls back to local; no target gets more than its spare."""
    s = Scheduler(stale_after_s=1000, smoothing_tau_s=0.0, sustain_s=0.0)
    s.update_edge(make_edge("X", t_exec_local_s=0.2, frame_bytes_offload=5000, unix_s=100.0))
    s.update_target(make_target("c", "cloud", capacity_fps=10.0, load_fps=0.0, unix_s=100.0))
    assert s.decide(100.0)["X"].placement == "cloud"
    t = 200.0
    for eid, nbytes in (("X", 5000), ("Q", 5000), ("Z", 50000)):
        s.update_edge(make_edge(eid, t_exec_local_s=0.2, frame_bytes_offload=nbytes, unix_s=t))
    s.update_target(make_target("c", "cloud", capacity_fps=10.0, load_fps=0.0, unix_s=t))
    for p in ("Q", "R"):
        s.update_target(
            make_target(
                p, "peer", profile=EDGE_PROFILE, capacity_fps=10.0, load_fps=0.0, link_rate_bps=2e6, unix_s=t
            )
        )
    got = {e: d.placement for e, d in s.decide(t).items()}
    on = [e for e, p in got.items() if p == "cloud"]
    assert len(on) <= 1, got  # 10 fps spare: room for one 10 fps edge
    assert not any(
        got.get(p.removeprefix("peer:"), "local") != "local" for p in got.values() if p.startswith("peer:")
    )


def test_the_dvfs_level_meets_a_latency_limit_tighter_than_the_frame_period() -> None:
    """Local work's latency is its execution time: a latency limit below the frame period is
    the deadline the level must meet (the slowest level that meets the period would break it)."""
    choices = {}
    for limit_s in (None, 0.06):
        s = Scheduler(stale_after_s=1000, max_latency_s=limit_s)
        s.update_edge(make_edge("X", t_exec_local_s=0.04, unix_s=100.0))
        d = s.decide(100.0)["X"]
        assert d.placement == "local" and d.dvfs is not None and d.dvfs.meets_deadline
        choices[limit_s] = d.dvfs
    period_s = make_edge("X").frame_period_s
    assert choices[None].t_exec_s <= period_s and choices[None].t_exec_s > 0.06  # slower, cheaper
    assert choices[0.06].t_exec_s <= 0.06 and choices[0.06].level_index > choices[None].level_index


def test_rate_window_follows_a_step_at_its_second_sample_and_not_at_one_outlier() -> None:
    from scheduler.policy import PolicyError, rate_window

    fast = [100e6, 98e6, 101e6, 99e6]
    # One slow put (a pause) among fast ones: the window is kept, the median stays fast.
    assert rate_window([*fast, 2e6], 100e6, 3.0) == [*fast, 2e6]
    # Two in a row 3x or more below the reported rate: only they count.
    assert rate_window([*fast[1:], 2e6, 2.1e6], 100e6, 3.0) == [2e6, 2.1e6]
    # ... and the same upwards (the link came back).
    assert rate_window([2e6, 2e6, 2e6, 90e6, 95e6], 2e6, 3.0) == [90e6, 95e6]
    # Two off in opposite directions are not one step.
    assert rate_window([*fast[:3], 2e6, 400e6], 100e6, 3.0) == [*fast[:3], 2e6, 400e6]
    # Within the ratio: noise, kept.
    assert rate_window([*fast, 40e6, 40e6], 100e6, 3.0) == [*fast, 40e6, 40e6]
    # Nothing reported yet, or too few samples: unchanged.
    assert rate_window([2e6, 2e6], None, 3.0) == [2e6, 2e6]
    assert rate_window([2e6], 100e6, 3.0) == [2e6]
    assert rate_window([90e6, 2e6], 100e6, 3.0, run=1) == [2e6]
    with pytest.raises(PolicyError):
        rate_window([1.0], 1.0, 3.0, run=0)


def test_an_offloads_round_trip_is_the_router_rtt_where_the_edge_measured_one() -> None:
    """The kernel's round trip to the router is the network's; the fragment-to-ack time also
    holds the fragment's own transfer and the cloud's store, so it is only the fallback."""
    from scheduler.profiles import load_profile
    from services.scheduler_service import SchedulerNode

    def tel(**kw: object) -> Telemetry:
        return _edge_telemetry(node_id="edge0", profile="raspberry-pi-5", exec_ms={}, **kw)

    prof = load_profile("raspberry-pi-5")
    assert SchedulerNode._edge_obs(tel(rtt_ms=900.0, router_rtt_ms=12.0), prof).rtt_s == pytest.approx(0.012)
    assert SchedulerNode._edge_obs(tel(rtt_ms=900.0), prof).rtt_s == pytest.approx(0.9)
    assert SchedulerNode._edge_obs(tel(router_rtt_ms=0.0, rtt_ms=900.0), prof).rtt_s == 0.0
    assert SchedulerNode._edge_obs(tel(), prof).rtt_s == 0.0


def _edge_telemetry(**kw: object) -> Telemetry:
    """An edge's telemetry with plain defaults (``kw`` overrides any of them)."""
    from proto import Telemetry

    fields: dict[str, object] = {
        "node_id": "e1",
        "role": "edge",
        "profile": "laptop-cpu",
        "unix_s": 100.0,
        "cpu_load": 0.5,
        "queue_depth": 0,
        "frames_behind": 0,
        "exec_ms": {"frame": 40.0},
        "link_rate_bps": 10e6,
        "bytes_sent": 0,
        "frames_done": 2,
        **kw,
    }
    return Telemetry(**fields)  # type: ignore[arg-type]


def _tel_key(tel: Telemetry) -> str:
    """Where ``tel``'s node puts its telemetry (the scheduler takes a node's own key only)."""
    from proto import Keys
    from services.config import Settings

    return Keys(Settings().site).telemetry(tel.node_id)


class _TelSample:
    def __init__(self, tel: Telemetry) -> None:
        import zenoh

        from proto import encode

        self.key_expr = _tel_key(tel)
        self.payload = zenoh.ZBytes(encode(tel))


def _clocked_scheduler(monkeypatch: pytest.MonkeyPatch) -> tuple[Any, list[float]]:
    """A SchedulerNode whose service clock is ``now[0]``."""
    from types import SimpleNamespace

    import services.scheduler_service as service
    from services.config import Settings
    from services.scheduler_service import SchedulerNode

    now = [1_000_000.0]
    real = service.time

    class Clock(SimpleNamespace):
        def __getattr__(self, name: str) -> object:
            return getattr(real, name)

    monkeypatch.setattr(service, "time", Clock(time=lambda: now[0]))
    return SchedulerNode(Settings()), now


def test_telemetry_sent_before_a_nodes_token_went_does_not_bring_it_back(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The cloud's last report arrives just after its liveliness DELETE: it used to make the
    dead cloud a target again, timed as fresh (its clock window went with it), for
    stale_after_s. Now a lost node's telemetry is ignored for LOST_QUIET_S, or until its token
    is back; one that goes on reporting past that is alive."""
    from types import SimpleNamespace

    import zenoh

    from services.scheduler_service import LOST_QUIET_S

    node, now = _clocked_scheduler(monkeypatch)
    t0 = now[0]

    def cloud(stamp_s: float) -> None:
        tel = _edge_telemetry(node_id="cloud", role="cloud", profile="cloud-gpu-server", unix_s=stamp_s)
        node._on_telemetry(_TelSample(tel))

    def token(alive: bool) -> None:
        kind = zenoh.SampleKind.PUT if alive else zenoh.SampleKind.DELETE
        node._on_liveliness(SimpleNamespace(kind=kind, key_expr=node.keys.alive("cloud")))

    cloud(t0)
    assert "cloud" in node.policy.targets
    now[0] = t0 + 3.0
    token(alive=False)
    assert "cloud" not in node.policy.targets
    now[0] = t0 + 3.05
    cloud(t0 + 2.9)  # sent before it went
    assert "cloud" not in node.policy.targets and node.stats()["telemetry_after_lost"] == 1
    now[0] = t0 + 3.0 + LOST_QUIET_S + 0.1
    cloud(now[0])  # still reporting: alive after all (its token's return went unheard)
    assert "cloud" in node.policy.targets
    token(alive=False)
    token(alive=True)  # back: its telemetry counts at once
    cloud(now[0])
    assert "cloud" in node.policy.targets


def test_one_edges_unpriceable_telemetry_does_not_stop_the_others_decisions() -> None:
    """A finite but absurd measured rate (1e-305 bit/s) is priced at MIN_RATE_BPS; an edge the
    cost model still cannot price is left out of the round (named in the status), and the
    others are decided (one such edge used to fail every round for every edge)."""
    from services.config import Settings
    from services.scheduler_service import MIN_RATE_BPS, SchedulerNode

    node = SchedulerNode(Settings())
    node._on_telemetry(_TelSample(_edge_telemetry(node_id="bad", link_rate_bps=1e-305, frames_left=9)))
    node._on_telemetry(_TelSample(_edge_telemetry(node_id="good", frames_left=9)))
    assert node.policy.edges["bad"].link_rate_bps == MIN_RATE_BPS
    node.policy.update_edge(make_edge("worse", t_exec_local_s=1e308, unix_s=100.0))
    decided = node.policy.decide(101.0)
    assert {"bad", "good"} <= set(decided) and "worse" not in decided
    assert "worse" in node.stats()["edges_unpriced"]


def test_a_profile_the_scheduler_cannot_load_is_named_once(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A profile file the scheduler's host lacks, or that is not text: named in the log once
    (not every second), listed in the status; a binary file no longer raises out of the callback."""
    from services.config import Settings
    from services.scheduler_service import SchedulerNode

    binary = tmp_path / "board.toml"
    binary.write_bytes(b"\xff\xfe\x00 not text")
    node = SchedulerNode(Settings())
    for _ in range(3):
        for name in ("/nonexistent/board.toml", str(binary)):
            node._on_telemetry(_TelSample(_edge_telemetry(profile=name, frames_left=9)))
    warned = [r.getMessage() for r in caplog.records if "does not load here" in r.getMessage()]
    assert len(warned) == 2 and node.policy.edges == {}
    assert set(node.stats()["profiles_not_loaded"]) == {"/nonexistent/board.toml", str(binary)}


def test_a_node_speaks_only_for_itself() -> None:
    """Telemetry is taken from a node's own key only, and the cloud's role from the cloud only.
    The scheduler believed the payload: from its own key (all the access control lets it put)
    one edge removed another from scheduling (frames_left 0), priced the cloud out, and offered
    a fast peer that did not exist, to which the other edge was then sent (the security
    review's reproduction)."""
    import zenoh

    from proto import encode
    from services.config import Settings
    from services.scheduler_service import SchedulerNode

    node = SchedulerNode(Settings())

    class On:
        def __init__(self, key_node: str, tel: Telemetry) -> None:
            self.key_expr = _tel_key(_edge_telemetry(node_id=key_node))
            self.payload = zenoh.ZBytes(encode(tel))

    node._on_telemetry(_TelSample(_edge_telemetry(node_id="edge0", frames_left=9)))
    assert "edge0" in node.policy.edges
    node._on_telemetry(On("edge1", _edge_telemetry(node_id="edge0", frames_left=0)))
    assert "edge0" in node.policy.edges  # not removed by edge1's word
    node._on_telemetry(On("edge1", _edge_telemetry(node_id="ghost", frames_left=0)))
    node._on_telemetry(_TelSample(_edge_telemetry(node_id="edge1", role="cloud", exec_ms={"frame": 1e5})))
    assert "ghost" not in node.policy.targets and "edge1" not in node.policy.targets
    node._on_telemetry(_TelSample(_edge_telemetry(node_id="cloud", role="edge", frames_left=9)))
    assert "cloud" not in node.policy.edges
    assert node.stats()["telemetry_rejected"] == 4
    node._on_telemetry(_TelSample(_edge_telemetry(node_id="cloud", role="cloud", profile="cloud-gpu-server")))
    assert "cloud" in node.policy.targets


def test_a_profile_named_in_telemetry_is_read_only_as_a_small_toml_file(tmp_path: Path) -> None:
    """A node's telemetry names its profile, and a path there was read on the scheduler's host:
    any file (``/etc/passwd``, the security review), of any size, each new name kept."""
    from scheduler.profiles import MAX_PROFILE_BYTES, ProfileError, load_profile
    from services.config import Settings
    from services.scheduler_service import MAX_BAD_PROFILES, SchedulerNode

    with pytest.raises(ProfileError, match=r"must be a \.toml file"):
        load_profile("/etc/passwd")
    big = tmp_path / "big.toml"
    big.write_bytes(b"#" * (MAX_PROFILE_BYTES + 1))
    with pytest.raises(ProfileError, match="is over"):
        load_profile(str(big))
    secret = tmp_path / "secret.toml"
    secret.write_text('password = "hunter2"\n')
    with pytest.raises(ProfileError) as err:  # named by what is wrong, not by its values
        load_profile(str(secret))
    assert "hunter2" not in str(err.value)
    node = SchedulerNode(Settings())
    for i in range(MAX_BAD_PROFILES + 10):
        node._on_telemetry(_TelSample(_edge_telemetry(node_id=f"e{i}", profile=f"/nowhere/{i}.toml")))
    assert len(node.stats()["profiles_not_loaded"]) == MAX_BAD_PROFILES
    assert not node.policy.edges


def test_a_fixed_placement_naming_a_peer_that_never_reports_is_named_once(
    caplog: pytest.LogCaptureFixture,
) -> None:
    """``FIXED_PLACEMENT=peer:edge9`` with no edge9 (misspelt) left every edge local, and the
    scheduler said nothing (the compose review)."""
    import logging

    from services.config import Settings
    from services.scheduler_service import FIXED_PEER_WARN_S, SchedulerNode
    from tests.test_offload import FakeBus, FakeSession

    s = Settings()
    s.scheduler.fixed_placement = "peer:edge9"
    node = SchedulerNode(s)
    node.session = FakeSession(FakeBus())  # type: ignore[assignment]
    node._on_telemetry(_TelSample(_edge_telemetry(node_id="edge0", frames_left=9)))
    with caplog.at_level(logging.WARNING):
        for t in (0.0, 1.0, FIXED_PEER_WARN_S + 0.5, FIXED_PEER_WARN_S + 5):
            node._publish_fixed("peer:edge9", 1000.0 + t)
    said = [r.getMessage() for r in caplog.records if "no telemetry from edge9" in r.getMessage()]
    assert len(said) == 1 and "targets: edge0" in said[0], said
    assert node._last_sent["edge0"][0] == "local"

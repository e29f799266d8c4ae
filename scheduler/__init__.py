"""edgerecon scheduler: device profiles, the seed paper's cost model and the placement policy.

Pure code: no networking and no imports from other edgerecon packages, so the service that
feeds it Zenoh telemetry can be replaced by plain dataclasses in tests. Every energy it reports
is modelled from device profiles and measured execution times, not measured.
"""

from scheduler.cost import (
    CostModelError,
    cache_hit_ratio,
    collab_cost,
    dvfs_energy_j,
    edp_js,
    energy_j,
    latency_s,
    offload_cost,
    transfer_time_s,
)
from scheduler.policy import (
    CLOUD,
    LOCAL,
    PEER_PREFIX,
    VIA_PREFIX,
    Decision,
    DvfsChoice,
    EdgeObservation,
    OptionCost,
    PolicyError,
    Scheduler,
    TargetObservation,
    Weights,
    assign,
    choose_dvfs_level,
    evaluate_option,
    options_for,
    parse_placement,
    placement_for,
)
from scheduler.profiles import DeviceProfile, DvfsLevel, ProfileError, list_profiles, load_profile

__all__ = [
    "CLOUD",
    "LOCAL",
    "PEER_PREFIX",
    "VIA_PREFIX",
    "CostModelError",
    "Decision",
    "DeviceProfile",
    "DvfsChoice",
    "DvfsLevel",
    "EdgeObservation",
    "OptionCost",
    "PolicyError",
    "ProfileError",
    "Scheduler",
    "TargetObservation",
    "Weights",
    "assign",
    "cache_hit_ratio",
    "choose_dvfs_level",
    "collab_cost",
    "dvfs_energy_j",
    "edp_js",
    "energy_j",
    "evaluate_option",
    "latency_s",
    "list_profiles",
    "load_profile",
    "offload_cost",
    "options_for",
    "parse_placement",
    "placement_for",
    "transfer_time_s",
]

"""The one configuration: every option validated (a misspelt one is an error at any depth),
listed with its default and meaning, and resolved in the documented order."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from pydantic import BaseModel, ValidationError
from typer.testing import CliRunner

from services.cli import app
from services.config import Settings, describe_options, load_settings


def _leaves(model: type[BaseModel], prefix: str = "") -> list[str]:
    out = []
    for name, info in model.model_fields.items():
        sub = info.annotation
        if isinstance(sub, type) and issubclass(sub, BaseModel):
            out += _leaves(sub, f"{prefix}{name}.")
        else:
            out.append(prefix + name)
    return out


@pytest.mark.parametrize(
    ("data", "where"),
    [
        ({"cloud": {"mesh_interval": 1}}, "cloud.mesh_interval"),
        ({"edge": {"params": {"fusion": {"voxel_size": 0.01}}}}, "edge.params.fusion.voxel_size"),
        ({"cloud": {"params": {"loop": {"min_inlier": 3}}}}, "cloud.params.loop.min_inlier"),
        ({"run": {"edge_overrides": {"edge1": {"cpu_shares": 0.5}}}}, "run.edge_overrides"),
        ({"sheduler": {}}, "sheduler"),
    ],
)
def test_a_misspelt_option_is_an_error_at_any_depth(tmp_path: Path, data: dict, where: str) -> None:
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps(data))
    with pytest.raises(ValidationError) as e:
        load_settings(cfg)
    assert ".".join(str(x) for x in e.value.errors()[0]["loc"]) == where


def test_a_misspelt_environment_variable_in_a_section_is_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("EDGERECON_EDGE__PARAMS__FUSION__VOXEL_SIZE_M", "0.01")
    assert load_settings().edge.params.fusion.voxel_size_m == 0.01
    monkeypatch.setenv("EDGERECON_EDGE__PARAMS__FUSION__VOXEL_SIZE", "0.01")
    with pytest.raises(ValidationError, match="voxel_size"):
        load_settings()


@pytest.mark.parametrize(
    ("var", "hint"),
    [
        ("EDGERECON_EDGE_ID", "two underscores: EDGERECON_EDGE__ID"),  # one underscore
        ("EDGERECON_EDGEE__ID", "did you mean EDGERECON_EDGE__ID"),  # a misspelt section
        ("EDGERECON_SITEE", "did you mean EDGERECON_SITE"),
    ],
)
def test_an_environment_variable_that_names_no_setting_is_an_error(
    monkeypatch: pytest.MonkeyPatch, var: str, hint: str
) -> None:
    """Outside a section the settings ignored it, so the setting it was meant for kept its
    default without a word (EDGERECON_EDGE_ID=edge5: the edge stayed edge0)."""
    monkeypatch.setenv(var, "edge5")
    with pytest.raises(ValueError, match=f"{var} names no setting .*{hint}"):
        load_settings()
    monkeypatch.delenv(var)
    for legit in ("EDGERECON_NUMBA", "EDGERECON_IMAGE", "EDGERECON_DATA_DIR", "EDGERECON_SITE"):
        monkeypatch.setenv(legit, "x")  # not settings, or a top-level one
    assert load_settings().site == "x"


def test_options_list_every_setting_with_its_default() -> None:
    opts = {name: (default, meaning) for name, default, meaning in describe_options()}
    assert list(opts) == _leaves(Settings)
    assert opts["edge.params.fusion.voxel_size_m"][0] == 0.02
    assert opts["cloud.store_path"][0] == "cloud-store/fragments.sqlite"
    assert all(meaning for _, meaning in opts.values())  # every option says what it does


def test_config_command_prints_the_resolved_configuration(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    cfg = tmp_path / "c.json"
    cfg.write_text(json.dumps({"cloud": {"mesh_interval_s": 3.0}, "edge": {"ack_timeout_s": 1.0}}))
    monkeypatch.setenv("EDGERECON_EDGE__ACK_TIMEOUT_S", "0.5")  # the environment over the file
    res = CliRunner().invoke(app, ["config", "--config", str(cfg)])
    assert res.exit_code == 0, res.output
    got = json.loads(res.stdout)
    assert got["cloud"]["mesh_interval_s"] == 3.0 and got["edge"]["ack_timeout_s"] == 0.5
    assert Settings(**got) == load_settings(cfg)
    res = CliRunner().invoke(app, ["config", "--options"])
    assert res.exit_code == 0 and "edge.params.fusion.voxel_size_m" in res.stdout


def test_settings_whose_fragments_could_not_be_sent_are_refused_at_the_start() -> None:
    # A fragment's blocks are cut to what fits the payload limit at worst (20 frames of 500
    # keypoints take up to 483 kB of it, a 16³ block 20.5 kB); under about 11.2 MB that leaves
    # room for fewer than 512 blocks, where one frame alone can need hundreds: refused, with
    # the least limit that works.
    with pytest.raises(ValidationError, match="raise max_payload_bytes to at least 11151839"):
        load_settings(overrides={"max_payload_bytes": 1_000_000})
    assert load_settings(overrides={"max_payload_bytes": 11_151_839})
    with pytest.raises(ValidationError, match="fewer than 512 voxel blocks"):
        load_settings(overrides={"max_payload_bytes": 11_151_838})
    # Fewer keypoints leave more room; 8³ blocks need as many voxels (4096 blocks).
    assert load_settings(
        overrides={"max_payload_bytes": 11_000_000, "edge": {"params": {"orb_features": 50}}}
    )
    with pytest.raises(ValidationError, match="fewer than 4096 voxel blocks of 8³"):
        load_settings(
            overrides={
                "max_payload_bytes": 8_000_000,
                "edge": {"params": {"fusion": {"block_resolution": 8}}},
            }
        )
    # A block budget set below that is refused too: it ended the edge on its first frame, with
    # a traceback in its log (the edge review).
    with pytest.raises(ValidationError, match="block_count 150 leaves a fragment room for fewer than 512"):
        load_settings(overrides={"edge": {"params": {"fusion": {"block_count": 150}}}})
    assert load_settings(overrides={"edge": {"params": {"fusion": {"block_count": 512}}}})
    # The fragment's decoded arrays must fit too: the budget is under both limits.
    huge = load_settings(overrides={"max_payload_bytes": 1 << 31})
    assert huge.fragment_bytes_limit() == huge.limits().max_decoded_bytes < 1 << 31


def test_a_list_or_dict_setting_in_the_environment_that_is_not_json_names_the_variable(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """pydantic-settings said only 'error parsing value for field "run" from source
    "EnvSettingsSource"'."""
    monkeypatch.setenv("EDGERECON_RUN__EDGE_OVERRIDES", "notjson")
    with pytest.raises(ValueError, match="EDGERECON_RUN__EDGE_OVERRIDES: not valid JSON"):
        load_settings()


@pytest.mark.parametrize(
    ("doc", "where", "why"),
    [
        ({"edge": {"ack_timeout_s": float("inf")}}, "ack_timeout_s", "finite number"),
        ({"edge": {"params": {"fusion": {"depth_max_m": float("inf")}}}}, "depth_max_m", "finite number"),
        ({"scheduler": {"decide_interval_s": 1e300}}, "decide_interval_s", "at most 1e\\+07 s"),
        ({"telemetry_interval_s": 1e9}, "telemetry_interval_s", "at most 1e\\+07 s"),
        ({"scheduler": {"alpha": 1e308}}, "alpha", "less than or equal to 1000000"),
    ],
)
def test_infinite_or_absurd_values_are_refused(doc: dict, where: str, why: str) -> None:
    """They passed: an infinite or 1e300 s interval overflowed the services' waits and killed
    their threads while the run went on (exit 0); config.json held Infinity, which is not JSON."""
    from pydantic import ValidationError

    with pytest.raises(ValidationError, match=f"(?s){where}.*{why}"):
        Settings.model_validate(doc)

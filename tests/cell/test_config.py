"""The config file: defaults, clear errors with the key named, environment overrides."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from cell.config import load_config, parse_config
from cell.core.errors import ConfigError


def test_defaults_are_the_built_in_cell() -> None:
    cfg = parse_config({})
    assert cfg.driver == "sim" and cfg.time_mode == "virtual"
    assert [c.name for c in cfg.scene().cameras] == ["left", "right"]


@pytest.mark.parametrize(
    ("raw", "key"),
    [
        ({"control": {"rate_hz": 500}}, "control.rate_hz"),
        ({"control": {"speed": 1}}, "control.speed"),
        ({"robot": {"time": "sometimes"}}, "robot.time"),
    ],
)
def test_bad_values_name_the_key(raw: dict[str, object], key: str) -> None:
    with pytest.raises(ConfigError, match=key.split(".")[-1]):
        parse_config(raw)


@pytest.mark.parametrize("g", [[], [1.0] * 5, [1.0] * 6 + [0.0] * 6, [-1.0] * 6])
def test_bad_gain_matrix_is_refused_at_load(g: list[float]) -> None:
    with pytest.raises(ConfigError, match=r"control\.gains\.g"):
        parse_config({"control": {"gains": {"g": g}}})


def test_environment_overrides_the_file(tmp_path: Path) -> None:
    path = tmp_path / "cell.yaml"
    path.write_text("control: {rate_hz: 50}\nstore: {path: a.db}\n", encoding="utf-8")
    cfg = load_config(path, env={"CELL_CONTROL_RATE_HZ": "100", "CELL_STORE_PATH": "b.db"})
    assert cfg.control.rate_hz == 100 and cfg.store.path == "b.db"


def test_unreadable_and_malformed_files(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="cannot read"):
        load_config(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("control: [1, 2\n", encoding="utf-8")
    with pytest.raises(ConfigError, match="not valid YAML"):
        load_config(bad)


# --- the cell's kinds, the world, and files written for earlier formats -------------------

# ../shared/DESIGN.md's example, verbatim: it must load unchanged.
DESIGN_EXAMPLE = """\
robot:   {driver: sim}                          # sim | abb | abb-egm
cameras:                                        # any number
  - {name: left,  source: sim, position: [3.2, -0.96, 1.3], look_at: [0.9, 0, 0.8],
     fov_deg: 30, resolution: [640, 480], rate_hz: 30, noise_px: 0.1}
  - {name: right, source: sim, position: [3.2,  0.96, 1.3], look_at: [0.9, 0, 0.8],
     fov_deg: 30, resolution: [640, 480], rate_hz: 30}   # 2.5 m away, 45° apart
world:                                          # the simulated world: sim robot or sim cameras
  objects:                                      # (top-level objects:/table: still load)
    - {name: dice1, kind: dice, size_m: 0.04, color: green, position: [0.9, -0.3, 0.42]}
    - {name: pad, kind: place, position: [1.0, 0.25, 0.40]}
control: {rate_hz: 50, gains: {p: 4.0}, stale_ms: 150}
api:     {host: 127.0.0.1, port: 8000}          # token from CELL_API_TOKEN
telemetry: {rerun: {save: runs/cell.rrd}}       # or spawn / connect: URL / off
store:   {path: var/cell.db}
"""

# ../shared/tools/random-scene --seed 7 --cameras 3 --noise 0.3, verbatim.
RANDOM_SCENE = """\
# random-scene --seed 7: 3 cameras spread over 49 degrees
robot: {driver: sim}
cameras:
  - {name: cam1, source: sim, position: [3.73, -1.99, 0.44], look_at: [0.9, 0.0, 0.8], fov_deg: 26.4, resolution: [640, 480], rate_hz: 30, noise_px: 0.3}
  - {name: cam2, source: sim, position: [3.43, -0.47, 1.08], look_at: [0.9, 0.0, 0.8], fov_deg: 24.2, resolution: [640, 480], rate_hz: 25, noise_px: 0.3}
  - {name: cam3, source: sim, position: [3.41, 0.64, 0.55], look_at: [0.9, 0.0, 0.8], fov_deg: 29.1, resolution: [800, 600], rate_hz: 20, noise_px: 0.3}
control: {rate_hz: 40}
"""  # noqa: E501

# A scene file of the earlier format: top-level objects and table, cameras without source.
OLD_SCENE = """\
cameras:
  - {name: a, distance: 2.5, azimuth: -20, elevation: 10}
  - {name: b, distance: 2.5, azimuth: 25, elevation: 10, noise_px: 0.2}
objects:
  - {name: d1, kind: dice, color: red, position: [0.9, -0.2, 0.47]}
table: {height_m: 0.45}
"""

ROOT = Path(__file__).resolve().parents[2]


def _write(tmp_path: Path, text: str, name: str = "cell.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def test_design_example_loads_unchanged(tmp_path: Path) -> None:
    cfg = load_config(_write(tmp_path, DESIGN_EXAMPLE), env={})
    scene = cfg.scene()
    assert [o.name for o in scene.objects] == ["dice1"]  # the simulated bodies
    assert [(p.name, p.position) for p in scene.places] == [("pad", (1.0, 0.25, 0.40))]
    assert [c.name for c in cfg.cameras] == ["left", "right"]
    assert cfg.cameras[0].noise_px == 0.1 and cfg.telemetry.rerun.save == "runs/cell.rrd"


def test_random_scene_output_loads_unchanged(tmp_path: Path) -> None:
    cfg = load_config(_write(tmp_path, RANDOM_SCENE), env={})
    assert [c.noise_px for c in cfg.scene().cameras] == [0.3, 0.3, 0.3]
    assert cfg.control.rate_hz == 40
    assert len(cfg.scene().objects) == 3  # the file names no world: the built-in dice


def test_top_level_objects_and_table_are_the_world(tmp_path: Path) -> None:
    cfg = load_config(_write(tmp_path, OLD_SCENE), env={})
    assert cfg.world is not None and cfg.world.table.height_m == 0.45
    assert [o.name for o in cfg.world.objects] == ["d1"]
    assert [c.source for c in cfg.cameras] == ["sim", "sim"]
    # the same file as a scene for the simulator alone gives the same world
    from drivers.sim.config import load_scene

    assert load_scene(_write(tmp_path, OLD_SCENE, "scene.yaml")).world == cfg.world


def test_world_in_both_forms_is_refused() -> None:
    with pytest.raises(ConfigError, match=r"^the configuration: objects: give the simulated"):
        parse_config({"objects": [], "world": {"objects": []}})


def test_a_bad_top_level_object_is_named_as_the_file_wrote_it() -> None:
    bad = {"objects": [{"name": "d", "kind": "dice", "position": [0.9, 0.3, 0.1]}]}
    with pytest.raises(ConfigError) as info:
        parse_config(bad)
    assert info.value.details["key"] == "objects[0].position"
    with pytest.raises(ConfigError) as info:
        parse_config({"world": bad})
    assert info.value.details["key"] == "world.objects[0].position"


@pytest.mark.parametrize(
    ("raw", "key", "reason"),
    [
        ({"objects": [{"name": "d", "kind": "ball", "position": [0.9, 0, 0.5]}]},
         "objects[0].kind", "unknown kind 'ball'; use one of dice, clutter, place"),
        ({"world": {"objects": [{"name": "d", "position": [0.9, 0, 0.5]}]}},
         "world.objects[0].kind", "missing"),
        ({"world": {"objects": [{"name": "p", "kind": "place", "position": [1, 0, 0.4],
                                 "mass_kg": 0.1}]}},
         "world.objects[0].mass_kg", "unknown key; known keys: name, kind, position, yaw_deg, "
         "size_m, thickness_m, color"),
        ({"world": {"objects": [{"name": "p", "kind": "place", "position": [3, 0, 0.4]}]}},
         "world.objects[0].position", "place 'p' at (3.000, 0.000) m is off the table"),
        ({"cameras": [{"name": "a", "fov_deg": 500, "distance": 2.5, "azimuth": 0,
                       "elevation": 0}]},
         "cameras[0].fov_deg", "Input should be less than or equal to 120"),
        ({"robot": {"motion": "teleport"}}, "robot.motion", "Input should be 'dynamic' or"),
        ({"robot": {"seed": True}}, "robot.seed", "Input should be a valid integer"),
    ],
)  # fmt: skip
def test_problems_name_the_key_as_written(raw: dict[str, object], key: str, reason: str) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(raw)
    assert info.value.details["key"] == key
    assert str(info.value.details["reason"]).startswith(reason)


@pytest.mark.parametrize(
    ("raw", "key", "sentence"),
    [
        ({"robot": {"driver": "kuka"}}, "robot.driver",
         "unknown driver 'kuka'; this build has sim, abb, abb-egm"),
    ],
)  # fmt: skip
def test_kinds_this_build_lacks_are_refused_in_one_sentence(
    raw: dict[str, object], key: str, sentence: str
) -> None:
    with pytest.raises(ConfigError) as info:
        parse_config(raw)
    assert info.value.message == f"the configuration: {key}: {sentence}"
    assert info.value.details["key"] == key


def test_simulator_keys_in_a_cell_that_simulates_nothing_are_refused() -> None:
    real = {"robot": {"driver": "abb"}, "cameras": [{"name": "c", "source": "opencv"}]}
    for key, world in (("world", {}), ("objects", []), ("table", {"height_m": 0.5})):
        with pytest.raises(ConfigError) as info:
            parse_config({**real, key: world})
        assert info.value.details["key"] == key
        assert info.value.message == (
            f"the configuration: {key}: only the simulator reads this, and this cell "
            "simulates nothing (robot.driver is 'abb' and no camera has source: sim)"
        )


def test_the_simulated_robot_owns_time_and_seed() -> None:
    cfg = parse_config({"robot": {"time": "wall", "seed": 7, "motion": "instant"}})
    assert (cfg.time_mode, cfg.seed, cfg.scene().robot.motion) == ("wall", 7, "instant")
    assert cfg.simulates and cfg.driver == "sim"


_NO_SIMULATOR = """
import sys
from cell.config import load_config
cfg = load_config(sys.argv[1] if len(sys.argv) > 1 else None, env={})
assert cfg.driver == "sim" and cfg.scene().cameras
loaded = sorted(m for m in sys.modules if m.split(".")[0] in ("drivers", "pybullet"))
print(" ".join(loaded))
"""


@pytest.mark.parametrize("text", [None, DESIGN_EXAMPLE, OLD_SCENE])
def test_loading_imports_no_simulator_and_no_driver(tmp_path: Path, text: str | None) -> None:
    """Reading a config loads the drivers' config models only: no pybullet, no driver."""
    args = [] if text is None else [str(_write(tmp_path, text))]
    out = subprocess.run(
        [sys.executable, "-c", _NO_SIMULATOR, *args],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT)},
    )
    assert out.returncode == 0, out.stderr
    loaded = set(out.stdout.split())
    assert "pybullet" not in loaded
    # the drivers' config models and the pure geometry they check against (no OpenCV
    # capture, no device, no socket)
    assert loaded == {
        "drivers",
        "drivers.abb",
        "drivers.abb.config",
        "drivers.abb.egm_config",
        "drivers.camera",
        "drivers.camera.config",
        "drivers.sim",
        "drivers.sim.config",
        "drivers.sim.model",
        "drivers.sim.optics",
    }


# --- environment overrides (pydantic-settings) -------------------------------------------


# As secrets.token_urlsafe(24) makes them: the token rule needs >= 128 random bits.
STRONG_TOKEN = "b7Qz2LxV0pNc9RkT4mWy1HsJ6dFe3GaU"


@pytest.mark.parametrize(
    ("token", "why"),
    [
        ("0123456789abcdef", "has at most 64 random bits (16 characters)"),
        ("passwordpassword1234", "has at most 120 random bits"),
        ("Z" * 40, "is mostly one character"),
        ("abcd" * 10, "is one short unit repeated"),
        ("ABCDEFGHIJKLMNOPQRSTUVWXYZ", "is a run of equal or neighbouring characters"),
    ],
)
def test_a_weak_api_token_in_the_file_is_refused_with_how_to_make_one(
    tmp_path: Path, token: str, why: str
) -> None:
    path = _write(tmp_path, f"api: {{token: '{token}'}}\n")
    with pytest.raises(ConfigError) as info:
        load_config(path, env={})
    msg = info.value.message
    assert info.value.details["key"] == "api.token"
    assert f"api.token: the token {why}" in msg, msg
    assert 'python -c "import secrets; print(secrets.token_urlsafe(32))"' in msg
    assert token not in msg


def test_a_strong_api_token_in_the_file_loads(tmp_path: Path) -> None:
    path = _write(tmp_path, f"api: {{token: {STRONG_TOKEN}}}\n")
    assert load_config(path, env={}).api.token == STRONG_TOKEN


def test_environment_is_read_from_the_process(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("CELL_API_TOKEN", STRONG_TOKEN)
    monkeypatch.setenv("CELL_API_HOST", "0.0.0.0")
    monkeypatch.setenv("CELL_API_PORT", "8123")
    monkeypatch.setenv("CELL_TELEMETRY", "spawn")
    monkeypatch.setenv("CELL_STORE_PATH", "")  # empty: not set
    cfg = load_config(None)
    assert (cfg.api.token, cfg.api.host, cfg.api.port) == (STRONG_TOKEN, "0.0.0.0", 8123)
    assert cfg.telemetry.rerun.mode == "spawn" and cfg.store.path == "var/cell.db"


def test_environment_overrides_a_short_form(tmp_path: Path) -> None:
    path = _write(tmp_path, "telemetry: {rerun: spawn}\n")
    cfg = load_config(path, env={"CELL_TELEMETRY": "off"})
    assert cfg.telemetry.rerun.mode == "off"


@pytest.mark.parametrize(
    ("env", "message"),
    [
        ({"CELL_API_PORT": "eighty"}, "CELL_API_PORT: Input should be a valid integer"),
        ({"CELL_TELEMETRY": "loud"}, "CELL_TELEMETRY: Input should be 'off', 'save'"),
        (
            {"CELL_CONTROL_RATE_HZ": "500"},
            "the built-in configuration: control.rate_hz: Input should be less than or "
            "equal to 250 (set by CELL_CONTROL_RATE_HZ)",
        ),
        (
            {"CELL_API_TOKEN": "short"},
            "api.token: the token has at most 30 random bits (5 characters); it needs 128",
        ),
    ],
)
def test_bad_environment_values_name_the_variable(env: dict[str, str], message: str) -> None:
    with pytest.raises(ConfigError) as info:
        load_config(None, env=env)
    assert message in info.value.message


# --- the command line ------------------------------------------------------------------


def _cell(*args: str, env: dict[str, str] | None = None) -> subprocess.CompletedProcess[str]:
    base = {k: v for k, v in os.environ.items() if not k.startswith("CELL_")}
    return subprocess.run(
        [sys.executable, "-m", "tools.cli", *args],
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env={**base, "PYTHONPATH": str(ROOT), **(env or {})},
    )


@pytest.mark.parametrize(
    ("text", "key", "sentence"),
    [
        ("robot: {driver: kuka}\n", "robot.driver", "unknown driver 'kuka'"),
        # a simulated robot with only a real camera: nothing could see the simulated arm
        ("cameras: [{name: c, source: opencv, device: 0}]\n", "cameras",
         "a simulated robot needs a simulated camera"),
    ],
)  # fmt: skip
def test_serve_with_a_cell_this_build_cannot_make_fails_at_start_in_one_line(
    tmp_path: Path, text: str, key: str, sentence: str
) -> None:
    path = _write(tmp_path, text)
    out = _cell("serve", "--config", str(path))
    assert out.returncode == 2
    assert out.stdout == ""
    assert out.stderr.count("\n") == 1 and "Traceback" not in out.stderr
    assert out.stderr.startswith(f"cell serve: {path}: {key}: ")
    assert sentence in out.stderr


def test_config_check_prints_the_resolved_config_that_loads_again(tmp_path: Path) -> None:
    path = _write(tmp_path, OLD_SCENE + "control: {rate_hz: 60}\n")
    out = _cell("config", "check", str(path), env={"CELL_API_PORT": "9001"})
    assert out.returncode == 0, out.stderr
    resolved = yaml.safe_load(out.stdout)
    assert resolved["api"]["port"] == 9001 and resolved["control"]["rate_hz"] == 60
    assert resolved["world"]["table"]["height_m"] == 0.45  # top-level table, as world
    assert resolved["control"]["gains"]["p"] == 4.0  # every default filled in
    again = _write(tmp_path, out.stdout, "resolved.yaml")
    assert load_config(again, env={}) == load_config(path, env={"CELL_API_PORT": "9001"})

    as_json = _cell("config", "check", str(path), "--format", "json")
    assert json.loads(as_json.stdout)["cameras"][1]["noise_px"] == 0.2


def test_config_check_never_prints_a_password_or_token(tmp_path: Path) -> None:
    """An ABB cell with an RWS password and an API token in the file: neither string is in
    the output of the real CLI, yaml or json; the output still says which keys are set."""
    password, token = "rws-Pa55word-not-robotics", "Fq7nW2cX9vB4zL1kJ8sD3hG6"
    path = _write(
        tmp_path,
        "robot:\n  driver: abb\n"
        f"  rws: {{url: 'http://127.0.0.1:8080', username: operator, password: '{password}'}}\n"
        "cameras:\n  - {name: left, source: sim, position: [3.2, -0.96, 1.3]}\n"
        f"api: {{token: {token}}}\n",
    )
    for fmt in ("yaml", "json"):
        out = _cell("config", "check", str(path), "--format", fmt)
        assert out.returncode == 0, out.stderr
        assert password not in out.stdout + out.stderr
        assert token not in out.stdout + out.stderr
        data = yaml.safe_load(out.stdout)  # JSON is YAML too
        assert data["robot"]["rws"]["password"] == "<secret, not shown>"
        assert data["robot"]["rws"]["username"] == "operator"  # not a secret
        assert data["api"]["token"] is None and data["api"]["token_file"] == "var/api-token"
        assert "api.token is set (not shown)" in out.stderr


def test_config_check_never_prints_the_token() -> None:
    out = _cell("config", "check", env={"CELL_API_TOKEN": "s3cret-token-0123456789"})
    assert out.returncode == 0
    assert "s3cret" not in out.stdout + out.stderr
    assert "api.token is set (not shown)" in out.stderr


@pytest.mark.parametrize(
    ("text", "line"),
    [
        ("control: {rate_hz: 500}\n", "control.rate_hz: Input should be less than or equal"),
        ("cameras: [{name: a, source: replay}]\n", "cameras[0].path: Field required"),
        ("control: [1, 2\n", "is not valid YAML at line 2"),
    ],
)
def test_config_check_refuses_a_bad_file_in_one_line(tmp_path: Path, text: str, line: str) -> None:
    path = _write(tmp_path, text)
    out = _cell("config", "check", str(path))
    assert out.returncode == 2 and out.stdout == ""
    assert out.stderr.count("\n") == 1 and line in out.stderr


def test_config_schema_is_the_json_schema_of_every_section() -> None:
    out = _cell("config", "schema")
    assert out.returncode == 0, out.stderr
    schema = json.loads(out.stdout)
    assert set(schema["properties"]) >= {"robot", "cameras", "world", "control", "api"}
    kinds = json.dumps(schema["$defs"]["WorldConfig"])
    assert "PlaceConfig" in kinds and "ObjectConfig" in kinds
    assert schema["$defs"]["RobotConfig"]["properties"]["driver"]["const"] == "sim"


# --- one definition per setting: the file's control section and the controller agree -------


@pytest.mark.parametrize(
    ("file_key", "file_value", "core_kwargs"),
    [
        ("lookahead_s", 1.5, {"lookahead_s": 1.5}),
        ("error", "polar", {"error": "polar"}),
        ("gains", {"i": -1.0}, {"i": -1.0}),
        ("gains", {"d": float("inf")}, {"d": float("inf")}),
        ("gains", {"g": [1.0] * 7}, {"gain_matrix": (1.0,) * 7}),
        ("broyden", {"forgetting": 0.0}, {"broyden": {"forgetting": 0.0}}),
        ("broyden", {"min_step_rad": -1.0}, {"broyden": {"min_step_rad": -1.0}}),
    ],
)
def test_the_file_and_the_controller_refuse_the_same_values(
    file_key: str, file_value: object, core_kwargs: dict[str, object]
) -> None:
    from cell.core.control import ControlConfig as Controller

    with pytest.raises(ConfigError, match=rf"control\.{file_key}"):
        parse_config({"control": {file_key: file_value}})
    with pytest.raises(ConfigError, match=r"^control\."):
        Controller(h=0.02, max_joint_speed=(1.0,) * 6, **core_kwargs)  # type: ignore[arg-type]


def test_the_file_hands_the_controller_its_own_broyden_model() -> None:
    from cell.core.control import BroydenConfig

    cfg = parse_config({"control": {"broyden": {"enabled": True, "forgetting": 0.9}}})
    assert isinstance(cfg.control.broyden, BroydenConfig)
    assert cfg.control.broyden == BroydenConfig(enabled=True, forgetting=0.9)
    assert parse_config({"control": {"broyden": True}}).control.broyden == BroydenConfig(
        enabled=True
    )
    assert not parse_config({}).control.broyden.enabled


def test_repeated_camera_names_are_refused_naming_them() -> None:
    cam = {"name": "left", "position": [3.2, -0.96, 1.3]}
    with pytest.raises(ConfigError, match=r"cameras: .*repeated: left"):
        parse_config({"cameras": [cam, dict(cam, position=[3.2, 0.96, 1.3])]})


def test_the_abb_driver_owns_its_robot_section() -> None:
    cam = {"name": "c", "distance": 2.5, "azimuth": 0, "elevation": 10}
    cfg = parse_config({"robot": {"driver": "abb", "host": "10.0.0.5"}, "cameras": [cam]})
    robot = cfg.robot
    assert robot.driver == "abb" and cfg.driver == "abb"
    assert (robot.host, robot.motion_port, robot.state_port) == ("10.0.0.5", 11000, 11002)  # type: ignore[union-attr]
    assert robot.max_points == 200  # type: ignore[union-attr]
    assert cfg.time_mode == "wall" and cfg.simulates  # mirror mode: simulated cameras
    with pytest.raises(ConfigError) as info:
        parse_config({"robot": {"driver": "abb", "motion_prt": 1}, "cameras": [cam]})
    assert info.value.details["key"] == "robot.motion_prt"
    with pytest.raises(ConfigError, match=r"rws\.gripper_signal needs rws\.url"):
        parse_config(
            {"robot": {"driver": "abb", "rws": {"gripper_signal": "DO1"}}, "cameras": [cam]}
        )
    with pytest.raises(ConfigError) as info:
        parse_config({"robot": {"driver": "abb", "max_points": 1}, "cameras": [cam]})
    assert info.value.details["key"] == "robot.max_points"

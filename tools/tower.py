"""The dice tower over REST: teach the two poses through the operator's stand-in, build the
tower with one ``POST /jobs``, and judge it from the simulator's truth.

Shared by ``cell demo`` (:mod:`tools.demo`) and ``cell bench tasks``
(:mod:`tools.bench.tasks`). Everything here goes through the REST API of a running cell:
``/calibrate``, ``/jog {"joints_deg"}`` to the truth's ``approach_joints_deg`` and
``grasp_joints_deg`` (what an operator reaches with a teach pendant), ``/teach``,
``POST /jobs {"task": "dice_tower", ...}``, the ``/events`` stream for the job's progress,
and ``/sim/truth`` for the errors in mm and degrees and for the tower's height.

Errors against the truth, per move, at the move's end (the server's snapshot, taken as
the job announced its next step: ``/sim/truth?event=ID``): with the gripper empty, the TCP
against the die nearest it (its centre, and its yaw modulo 90°); holding a die, that die
against where it should stand (the top of the stack on the pad, centred and squared to the
die below).
"""

from __future__ import annotations

import contextlib
import json
import math
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import httpx
import numpy as np

from cell.core.errors import CellError
from cell.core.types import FloatArray

TASK = "dice_tower"
STREAM_S = 1.0
"""How long (s) each ``/events`` stream of the job follower lasts before it resumes."""
STACK_TOL_M = 0.002
"""How far (m) the tower's height may differ from count × die size for it to stand."""


class RestClient:
    """A small client for the cell's REST API (bearer token); errors become ``CellError``."""

    def __init__(self, url: str, token: str) -> None:
        self.url = url
        self.token = token
        self.http = httpx.Client(
            base_url=url, headers={"Authorization": f"Bearer {token}"}, timeout=600.0
        )

    def call(self, method: str, path: str, json_body: Any = None) -> Any:
        """One request; the JSON answer, or ``CellError`` naming the code and message."""
        resp = self.http.request(method, path, json=json_body)
        if resp.status_code >= 400:
            try:
                err = resp.json().get("error", {})
            except ValueError:
                err = {"code": resp.status_code, "message": resp.text[:200]}
            raise CellError(f"{method} {path}: {err.get('code')}: {err.get('message')}")
        return resp.json()

    def wait(
        self, href: str, poll_s: float = 0.05, ended: threading.Event | None = None
    ) -> dict[str, Any]:
        """Poll a job until it has ended; its record. With ``ended`` (set when the job's end
        event arrives), asked again as soon as it is set, else every ``poll_s``: each
        request costs the cell's own thread a millisecond or two, which a long job's 20
        polls a second made seconds."""
        while True:
            job: dict[str, Any] = self.call("GET", href)
            if job["state"] in ("succeeded", "failed", "cancelled"):
                return job
            if ended is not None:
                ended.wait(poll_s)
            else:
                time.sleep(poll_s)

    def job(
        self, method: str, path: str, json_body: Any = None, poll_s: float = 0.05
    ) -> dict[str, Any]:
        """Start a job, wait for it (polled every ``poll_s``), and raise ``CellError``
        unless it succeeded."""
        job = self.wait(self.call(method, path, json_body)["href"], poll_s)
        if job["state"] != "succeeded":
            err = job.get("error") or {}
            raise CellError(f"{path} job {job['state']}: {err.get('code')}: {err.get('message')}")
        return job

    def truth(self) -> dict[str, Any]:
        """``GET /sim/truth``."""
        out: dict[str, Any] = self.call("GET", "/sim/truth")
        return out

    def truth_at(self, event: int | None) -> dict[str, Any]:
        """``GET /sim/truth?event=ID``: the truth as it stood when that job event was
        published; the truth now for None."""
        if event is None:
            return self.truth()
        out: dict[str, Any] = self.call("GET", f"/sim/truth?event={event}")
        return out

    def close(self) -> None:
        """Close the connection pool."""
        self.http.close()


# --- teaching through the stand-in ------------------------------------------------------


@dataclass(frozen=True)
class Taught:
    """What the operator's stand-in taught: the die shown at the grasp, and the place."""

    die: str
    place: str


def teach_by_stand_in(api: RestClient, say: Callable[[str], None] = print) -> Taught:
    """Jog to a die's grasp pose and teach ``grasp`` (``object: dice``), then to the pad's
    pose and teach ``place``, coming down to each from straight above; end at home.

    Raises ``CellError`` when the scene has no reachable die or place."""
    truth = api.truth()
    home = api.call("GET", "/status")["joints_deg"]
    dice = [
        (n, d)
        for n, d in sorted(truth["dice"].items())
        if d.get("grasp_joints_deg") and d.get("approach_joints_deg")
    ]
    places = [
        (n, p)
        for n, p in sorted(truth.get("places", {}).items())
        if p.get("grasp_joints_deg") and p.get("approach_joints_deg")
    ]
    if not dice or not places:
        raise CellError("the scene needs a die and a place that the arm reaches")
    die, d = dice[0]
    place, p = places[0]
    for q in (d["approach_joints_deg"], d["grasp_joints_deg"]):
        api.call("POST", "/jog", {"joints_deg": q})
    api.call("POST", "/teach", {"name": "grasp", "object": "dice"})
    api.call("POST", "/jog", {"joints_deg": d["approach_joints_deg"]})
    say(f'2. taught "grasp" at {die} (the stand-in\'s grasp_joints_deg)')
    for q in (p["approach_joints_deg"], p["grasp_joints_deg"]):
        api.call("POST", "/jog", {"joints_deg": q})
    api.call("POST", "/teach", {"name": "place"})
    api.call("POST", "/jog", {"joints_deg": p["approach_joints_deg"]})
    api.call("POST", "/jog", {"joints_deg": home})
    say(f'3. taught "place" on {place}, a die\'s height above the pad; back home')
    return Taught(die, place)


# --- following the job ------------------------------------------------------------------


@dataclass
class StepEnd:
    """A step of the job that ended, and the truth at its end."""

    step: str
    details: dict[str, Any]
    truth: dict[str, Any]


@dataclass
class JobRun:
    """The tower job as it ran: its record, each step's end, and its durations."""

    job: dict[str, Any]
    steps: list[StepEnd] = field(default_factory=list)
    cell_s: float = math.nan
    wall_s: float = math.nan


class _Follower(threading.Thread):
    """Reads ``/events``: each new step of the job (with the event's id, whose truth
    snapshot is the previous step's end) and the job's last event (the last step's end);
    calls ``on_step(step, details)`` for the progress line."""

    def __init__(
        self, api: RestClient, since: int, on_step: Callable[[str, dict[str, Any]], None]
    ) -> None:
        super().__init__(name="tower-follower", daemon=True)
        self.api = api
        self.since = since
        self.on_step = on_step
        self.job_id: str | None = None
        #: (step, details, id of the event that announced it), in order
        self.begun: list[tuple[str, dict[str, Any], int]] = []
        #: the id of the job's event that said it ended
        self.ended: int | None = None
        #: set when that event arrives (or the follower stops)
        self.finished = threading.Event()
        self.stop = threading.Event()
        self.ready = threading.Event()
        self._client = httpx.Client(
            base_url=api.url, headers={"Authorization": f"Bearer {api.token}"}, timeout=None
        )

    def _events(self) -> Iterator[tuple[int, dict[str, Any]]]:
        # short streams, resumed after the last event seen: the server ends each by itself,
        # so none is left open when the server shuts down
        while not self.stop.is_set():
            params = {"since": self.since, "timeout_s": STREAM_S}
            with self._client.stream("GET", "/events", params=params) as resp:
                self.ready.set()
                kind, ev_id = "", 0
                for line in resp.iter_lines():
                    if line.startswith("id:"):
                        with contextlib.suppress(ValueError):
                            ev_id = int(line[3:].strip())
                            self.since = max(self.since, ev_id)
                    elif line.startswith("event:"):
                        kind = line[6:].strip()
                    elif line.startswith("data:") and kind == "job":
                        with contextlib.suppress(ValueError):
                            yield ev_id, json.loads(line[5:])

    def run(self) -> None:
        # closing the client ends the stream from the main thread: whatever that raises here
        with contextlib.suppress(Exception):
            for ev_id, data in self._events():
                if self.job_id is None or data.get("job_id") != self.job_id:
                    continue
                if data.get("state") in ("succeeded", "failed", "cancelled"):
                    self.ended = ev_id
                    self.finished.set()
                    continue
                step = data.get("step")
                if not isinstance(step, str):
                    continue
                details = {k: v for k, v in data.items() if k not in ("job_id", "state", "step")}
                self.begun.append((step, details, ev_id))
                self.on_step(step, details)
        self.ready.set()
        self.finished.set()

    def close(self) -> None:
        """Stop after the current stream (at most :data:`STREAM_S`) and close the client."""
        self.stop.set()
        self.join(STREAM_S + 5.0)
        self._client.close()


def step_ends(
    begun: list[tuple[str, dict[str, Any], int]],
    ended: int | None,
    truth_at: Callable[[int | None], dict[str, Any]],
) -> list[StepEnd]:
    """Each step with the truth at its end: the snapshot of the event that announced the
    next step, and for the last step that of the job's end event (``truth_at(None)``, the
    truth now, where the stream missed it)."""
    out = []
    for i, (step, details, _) in enumerate(begun):
        end = begun[i + 1][2] if i + 1 < len(begun) else ended
        out.append(StepEnd(step, details, truth_at(end)))
    return out


def run_tower_job(
    api: RestClient,
    count: int = 3,
    on_step: Callable[[str, dict[str, Any]], None] | None = None,
) -> JobRun:
    """``POST /jobs {"task": "dice_tower", "params": {"grasp", "place", "count"}}`` and
    follow it to its end. Each step's truth is the simulator's snapshot at the step's end
    (``/sim/truth?event=ID``, taken by the server as the job announced the next step), so a
    row never shows a later pose."""
    since = _last_event_id(api)
    follower = _Follower(api, since, on_step or (lambda step, details: None))
    follower.start()
    follower.ready.wait(10.0)
    t_cell = api.call("GET", "/status")["time_s"]
    t0 = time.perf_counter()
    try:
        body = {"task": TASK, "params": {"grasp": "grasp", "place": "place", "count": count}}
        started = api.call("POST", "/jobs", body)
        follower.job_id = started["job_id"]
        # asked once a second, and at once when the job's end event comes
        job = api.wait(started["href"], poll_s=1.0, ended=follower.finished)
        wall = time.perf_counter() - t0
        cell = api.call("GET", "/status")["time_s"]
        deadline = time.monotonic() + 5.0
        while follower.ended is None and time.monotonic() < deadline:
            time.sleep(0.05)  # the job's last event reaches the follower
    finally:
        follower.close()
    steps = step_ends(follower.begun, follower.ended, api.truth_at)
    cell_s = (cell - t_cell) if cell is not None and t_cell is not None else math.nan
    return JobRun(job, steps, cell_s=cell_s, wall_s=wall)


def _last_event_id(api: RestClient) -> int:
    """The id of the newest event so far (the follower replays nothing before it)."""
    with (
        contextlib.suppress(httpx.HTTPError, ValueError),
        api.http.stream("GET", "/events", params={"since": 0, "timeout_s": 0.2}) as resp,
    ):
        last = 0
        for line in resp.iter_lines():
            if line.startswith("id:"):
                last = max(last, int(line[3:].strip()))
        return last
    return 0


# --- judging from the truth -------------------------------------------------------------


def yaw_deg(r: FloatArray) -> float:
    """The yaw (deg) of a rotation's x axis in the horizontal plane."""
    return math.degrees(math.atan2(float(r[1, 0]), float(r[0, 0])))


def yaw_gap_deg(a: FloatArray, b: FloatArray) -> float:
    """The yaw between two square things (a die, the gripper's fingers), modulo 90°, deg."""
    return abs(math.remainder(yaw_deg(a) - yaw_deg(b), 90.0))


@dataclass(frozen=True)
class MoveError:
    """One move's error against the truth: horizontal (mm), vertical (mm, + above) and yaw
    (deg, modulo 90°), and what it was measured against."""

    xy_mm: float
    z_mm: float
    yaw_deg: float
    against: str


def support(truth: dict[str, Any], place: str) -> tuple[FloatArray, float, str]:
    """Where the next die should stand on ``place``'s stack: (pose 4×4 whose origin is the
    top face's centre, that face's height is its z; the top die's edge or 0; name)."""
    pad = truth["places"][place]
    stack = pad.get("stack") or []
    if not stack:
        return np.asarray(pad["pose"], dtype=float), 0.0, place
    top = truth["dice"][stack[-1]]
    pose = np.asarray(top["pose"], dtype=float).copy()
    pose[2, 3] += float(top["size_m"]) / 2
    return pose, float(top["size_m"]), stack[-1]


def move_error(truth: dict[str, Any], place: str) -> MoveError:
    """The error, as the truth stands, of the move that has just ended (see the module)."""
    tool = np.asarray(truth["tool_pose"], dtype=float)
    held = truth["gripper"]["holding"]
    if held is not None and held in truth["dice"]:
        die = truth["dice"][held]
        pose = np.asarray(die["pose"], dtype=float)
        base, _, name = support(truth, place)
        goal = base[:3, 3] + np.array([0.0, 0.0, float(die["size_m"]) / 2])
        d = pose[:3, 3] - goal
        return MoveError(
            float(np.hypot(d[0], d[1]) * 1e3),
            float(d[2] * 1e3),
            yaw_gap_deg(pose[:3, :3], base[:3, :3]),
            f"{held} over {name}",
        )
    stacked = set(truth["places"][place].get("stack") or [])
    free = {n: d for n, d in truth["dice"].items() if n not in stacked} or truth["dice"]
    name, die = min(
        free.items(),
        key=lambda kv: float(np.linalg.norm(np.asarray(kv[1]["pose"])[:3, 3] - tool[:3, 3])),
    )
    pose = np.asarray(die["pose"], dtype=float)
    d = tool[:3, 3] - pose[:3, 3]
    return MoveError(
        float(np.hypot(d[0], d[1]) * 1e3),
        float(d[2] * 1e3),
        yaw_gap_deg(tool[:3, :3], pose[:3, :3]),
        f"TCP at {name}",
    )


@dataclass(frozen=True)
class Placement:
    """One die of the tower: its level (0 on the pad) and its offset from the die below
    (or the pad's centre), horizontally in mm and in yaw (deg, modulo 90°)."""

    die: str
    level: int
    offset_mm: float
    yaw_deg: float


@dataclass(frozen=True)
class TowerVerdict:
    """The tower as the truth sees it."""

    stack: list[str]
    height_m: float
    expected_m: float
    placements: list[Placement]
    stands: bool


def judge_tower(truth: dict[str, Any], place: str, count: int) -> TowerVerdict:
    """Whether ``count`` dice stand one on another on ``place`` (the truth's stack, its
    height within :data:`STACK_TOL_M` of ``count`` dice, the gripper holding none)."""
    pad = truth["places"][place]
    stack = list(pad.get("stack") or [])
    sizes = [float(d["size_m"]) for d in truth["dice"].values()]
    size = sizes[0] if sizes else 0.0
    expected = count * size
    height = float(pad.get("height_m", 0.0))
    below = np.asarray(pad["pose"], dtype=float)
    placements = []
    for level, name in enumerate(stack):
        pose = np.asarray(truth["dice"][name]["pose"], dtype=float)
        off = pose[:2, 3] - below[:2, 3]
        placements.append(
            Placement(
                name,
                level,
                float(np.hypot(off[0], off[1]) * 1e3),
                yaw_gap_deg(pose[:3, :3], below[:3, :3]),
            )
        )
        below = pose
    stands = (
        len(stack) == count
        and abs(height - expected) <= STACK_TOL_M
        and truth["gripper"]["holding"] is None
    )
    return TowerVerdict(stack, height, expected, placements, stands)


def move_rows(run: JobRun, place: str) -> list[dict[str, Any]]:
    """Each move of the job's result with its error from the truth at its step's end (the
    first unmatched step end of the same name, in order); ``None`` where none matched."""
    result = run.job.get("result") or {}
    ends = list(run.steps)
    rows = []
    for move in result.get("moves", []):
        err: MoveError | None = None
        for i, end in enumerate(ends):
            if end.step == move.get("step"):
                err = move_error(end.truth, place)
                del ends[: i + 1]
                break
        rows.append({"move": move, "error": err})
    return rows


# --- one whole session ------------------------------------------------------------------


@dataclass
class TowerReport:
    """A whole tower session: calibration, teaching, the job and the verdict."""

    condition_number: float
    taught: Taught
    run: JobRun
    moves: list[dict[str, Any]]
    verdict: TowerVerdict
    calibration_warnings: list[dict[str, Any]]

    @property
    def grasps(self) -> list[dict[str, Any]]:
        """The job result's grasps (die, holding, closed)."""
        return list((self.run.job.get("result") or {}).get("grasps", []))


def build_tower(
    api: RestClient,
    count: int = 3,
    say: Callable[[str], None] = print,
    on_step: Callable[[str, dict[str, Any]], None] | None = None,
) -> TowerReport:
    """Calibrate, teach through the stand-in, build the tower with one job, judge it."""
    t = time.perf_counter()
    cal = api.job("POST", "/calibrate", poll_s=0.2)["result"]
    say(
        f"1. calibrated: condition number {cal['condition_number']:.1f} "
        f"({time.perf_counter() - t:.1f} s)"
    )
    for w in cal.get("warnings", []):
        say(f"   warning {w['code']}: {w['message']}")
    taught = teach_by_stand_in(api, say)
    say(f'4. building the tower of {count} dice: POST /jobs {{"task": "{TASK}"}}')
    run = run_tower_job(api, count, on_step)
    final = run.steps[-1].truth if run.steps else api.truth()
    return TowerReport(
        condition_number=float(cal["condition_number"]),
        taught=taught,
        run=run,
        moves=move_rows(run, taught.place),
        verdict=judge_tower(final, taught.place, count),
        calibration_warnings=list(cal.get("warnings", [])),
    )

"""Pick dice and stack them on a taught place: the body of ``pick_place`` and ``dice_tower``.

The operator teaches two poses: ``grasp`` at one die (``{"object": "dice"}``) and ``place``
(an absolute pose, holding nothing, at the height where a held die rests on the pad).
Everything else comes from the images (thesis §3.2, §4.4, Fig. 4.15 and 4.17): for each die

    to_taught  back to the taught grasp's look, from straight above (a servo move): there
               the tool has the taught grasp's orientation exactly, whatever it had (home's,
               the place's); every move after keeps it, as the held die's image point
               (Primitives.held) assumes
    find_tower (level n > 0) the die placed last, seen whole while the gripper is away
    lift_off   straight up from the taught spot (skipped when the die to take lies there)
    approach   high above the die, then hover HOVER_EDGES die edges above it, then descend
               onto it: each an alignment of the held die's image point with the die's
               (re-measured after every step), by moves that keep the tool's world
               orientation (Primitives.hold_align; the reach is checked first)
    turn       the die's yaw (mod 90°, corrected for the line of sight) by the flange joint
    grip       then turn back and lift straight up
    to_place   level 0: the taught place (hover, then down, on the servo);
               level n: one edge (and a clearance) above the centre of the die below, as
               found at find_tower (hover, then down)
    release    open, lift straight up.

Before any motion, every die the job will take is found and checked for reach
(``OBJECT_NOT_FOUND``, ``TARGET_UNREACHABLE``).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from cell.core.errors import NotCalibrated, ObjectNotFound, TargetUnknown
from cell.runtime.coordinator import CellRuntime, taught_goal
from cell.runtime.dice_view import Die
from tasks.primitives import (
    HOVER_EDGES,
    GraspReport,
    MoveReport,
    PlacedReport,
    Primitives,
    ProgressFn,
    TaughtGrasp,
    edge_of,
)

_NAME = r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$"
_RELEASE_CLEARANCE_EDGES = 0.1  # a die is let go this far above the one below (fraction)


class StackParams(BaseModel):
    """The taught grasp (at a die) and place, and the segment times (s)."""

    model_config = ConfigDict(extra="forbid")

    grasp: str = Field("grasp", pattern=_NAME, description="target taught at a die")
    place: str = Field("place", pattern=_NAME, description="target taught at the place")
    approach_s: float = Field(3.0, gt=0.0, le=60.0, description="time of a long move (s)")
    short_s: float = Field(1.5, gt=0.0, le=60.0, description="time of a short move (s)")


class StackResult(BaseModel):
    """Each move's final residual, each grasp, each die placed, and how many."""

    moves: list[MoveReport]
    grasps: list[GraspReport]
    placed: list[PlacedReport]
    count: int


def check(runtime: CellRuntime, params: StackParams) -> None:
    """At submission: no part in the gripper (and no recovery owed), a calibration, a
    grasp taught at a die and a taught place."""
    runtime.check_gripper_empty("a job that stacks dice")
    if runtime.store.active_calibration() is None:
        raise NotCalibrated("the job servos on the Jacobian: calibrate the cell first")
    TaughtGrasp.load(runtime, params.grasp)
    rec = runtime.store.get_target(params.place)
    if rec is None:
        raise TargetUnknown(f"there is no taught target named {params.place!r}", name=params.place)
    runtime.camera_guard.require_target(rec)


def _near(dice: list[Die], points: np.ndarray, cams: list[str], within: float) -> list[Die]:
    """Dice whose top centre lies within ``within`` die edges of ``points`` (k, 2) in every
    camera, nearest first."""
    out = []
    for d in dice:
        if any(c not in d.views or d.views[c].edge is None for c in cams):
            continue
        rel = [
            float(np.linalg.norm(d.views[c].centroid - points[i]) / np.linalg.norm(edge_of(d, c)))
            for i, c in enumerate(cams)
        ]
        if max(rel) < within:
            out.append((sum(rel), d))
    return [d for _, d in sorted(out, key=lambda x: x[0])]


def _at(die: Die, grasp: TaughtGrasp, cams: list[str]) -> bool:
    """Whether ``die`` lies where the taught die lay: its centre within a quarter of its
    edge of the taught die's centre in every camera (the gripper is over it at the
    taught pose)."""
    return all(
        float(np.linalg.norm(die.views[c].centroid - grasp.center[i]))
        < 0.25 * float(np.linalg.norm(grasp.edge[i]))
        for i, c in enumerate(cams)
    )


def _tower_top(
    dice: list[Die], at_place: np.ndarray, cams: list[str], carried: Die, level: int
) -> Die:
    """The die placed last on the tower of ``level`` dice: the one of the carried die's
    colour nearest the place.

    Raises:
        ObjectNotFound: it is not seen on the place.
    """
    # a die standing on another may show no vertical edge of its own: the carried die's
    # edge (on the table) is the scale
    near = []
    for d in dice:
        if d.color != carried.color or any(c not in d.views for c in cams):
            continue
        rel = [
            float(np.linalg.norm(d.views[c].centroid - at_place[i]))
            / float(np.linalg.norm(edge_of(carried, c)))
            for i, c in enumerate(cams)
        ]
        if max(rel) < 2.0 + 1.5 * level:
            near.append((sum(rel), d))
    near.sort(key=lambda x: x[0])
    if not near:
        raise ObjectNotFound(
            f"the die just placed ({carried.label}, {carried.color}) is not found on the place",
            die=carried.label,
        )
    return near[0][1]


def _fixed(points: np.ndarray) -> Callable[[list[Die]], np.ndarray]:
    """An aim that does not depend on the dice: ``points`` (k, 2) px."""

    def aim(_dice: list[Die]) -> np.ndarray:
        return points

    return aim


async def stack(
    runtime: CellRuntime,
    params: StackParams,
    progress: ProgressFn,
    count: int,
    first: str | None = None,
) -> StackResult:
    """Stack ``count`` dice on the place; see the module docstring."""
    p = Primitives(runtime, progress)
    cams = p.cameras
    grasp = TaughtGrasp.load(runtime, params.grasp)
    place_rec = runtime.store.get_target(params.place)
    if place_rec is None:
        raise TargetUnknown(f"there is no taught target named {params.place!r}", name=params.place)
    runtime.camera_guard.require_target(place_rec)
    place = taught_goal(place_rec, runtime.active_calibration()).points
    assert place is not None
    await p.do_testmovements()
    progress("find_dice")
    gripper = await p.find_gripper()
    dice = await p.find_dice()
    at_place = p.held(grasp, place)
    taken = {d.label for d in _near(dice, at_place, cams, 3.0)}
    free = [d for d in dice if d.label not in taken and all(c in d.views for c in cams)]
    if len(free) < count:
        raise ObjectNotFound(
            f"found {len(free)} dice seen by every camera away from the place; the job needs "
            f"{count}",
            found=[d.label for d in free],
            needed=count,
        )
    if first is not None:
        if first not in [d.label for d in free]:
            raise ObjectNotFound(
                f"no die labelled {first!r} is seen by every camera away from the place",
                die=first,
                found=[d.label for d in free],
            )
        free.sort(key=lambda d: d.label != first)
    chosen = free[:count]
    for d in chosen:  # before any motion: every die the job takes must be in reach
        hover = p.determine_affine_transformation(gripper, d, grasp, above_edges=HOVER_EDGES)
        await p.check_reach(
            hover,
            f"{d.label} ({d.color})",
            held_at=(grasp, (await p.above(d, HOVER_EDGES))([])),
            start=grasp.marker,
        )
    placed: list[PlacedReport] = []
    taught_up = p.up_from(grasp.marker, list(grasp.edge))
    carried: Die | None = None  # the die placed last
    released: np.ndarray | None = None  # (k, 2) px: where its centre was let go
    for level, die in enumerate(chosen):
        label = die.label
        hover = p.determine_affine_transformation(gripper, die, grasp, above_edges=HOVER_EDGES)
        await p.check_reach(
            hover,
            f"{label} ({die.color})",
            held_at=(grasp, (await p.above(die, HOVER_EDGES))([])),
            start=grasp.marker,
        )
        # The taught grasp's orientation first: back to its look, from straight above. The
        # servo holds the look, which at the taught pose is the taught orientation exactly;
        # every move after holds it (HOLD_DIRECTIONS), as Primitives.held assumes.
        await p.move(
            None,
            grasp.marker,
            params.approach_s,
            via=[grasp.marker + 2 * HOVER_EDGES * taught_up[:, None, :]],
            step="to_taught",
            die=label,
        )
        below: np.ndarray | None = None  # (k, 2) px: the centre of the tower's top die

        async def find_tower(
            last: bool,
            below: np.ndarray | None,
            carried: Die | None,
            released: np.ndarray | None,
            level: int = level,
        ) -> np.ndarray | None:
            # the tower's top die, seen by every camera while the gripper is away from it;
            # the arm can hide it from a camera at one pose: looked for again at the next,
            # and at the last, where the held die's centre was let go (Primitives.held)
            if carried is None or below is not None:
                return below
            progress("find_tower")
            try:
                top = _tower_top(await p.find_dice(), at_place, cams, carried, level)
            except ObjectNotFound:
                if last and released is not None:
                    return released
                if last:
                    raise
                return None
            return np.stack([top.views[c].centroid for c in cams])

        below = await find_tower(False, below, carried, released)
        if not _at(die, grasp, cams):
            lifted = p.held(grasp, await p.find_gripper()) + 2 * HOVER_EDGES * taught_up
            await p.hold_align(grasp, _fixed(lifted), step="lift_off", die=label, tries=2)
            below = await find_tower(False, below, carried, released)
            # approach high, hover, measure again, descend
            await p.hold_align(
                grasp, await p.above(die, 2 * HOVER_EDGES), step="approach", die=label, tries=6
            )
            below = await find_tower(False, below, carried, released)
            await p.hold_align(grasp, await p.above(die, HOVER_EDGES), step="hover", die=label)
        await p.hold_align(grasp, await p.above(die, 0.0), step="descend", die=label)
        # The yaw last, at the grasp height (the open fingers clear a die turned by up to
        # 45°): the die's image yaw, corrected by the line of sight's turn, since the tool
        # kept its world orientation.
        yaw = p.die_yaw(die, grasp, sight=True)
        await p.turn(yaw, die=label)
        await p.grip(label)
        runtime.dice_view.forget(label)
        await p.turn(-yaw, die=label)
        here = await p.find_gripper()
        edges = [edge_of(die, c) for c in cams]
        ups = p.up_from(here, edges)
        lifted = p.held(grasp, here) + HOVER_EDGES * ups
        await p.hold_align(grasp, _fixed(lifted), step="lift", die=label, tries=2)
        below = await find_tower(True, below, carried, released)
        if below is None:
            await p.move(
                None,
                place,
                params.approach_s,
                via=[place + HOVER_EDGES * p.up_from(here, edges, to=place)[:, None, :]],
                step="to_place",
                die=label,
            )
        else:
            # onto the die below, one edge (and a clearance) above its centre; the edge
            # measured on the held die where it lay on the table, as for the taught place
            # (one on the pad is measured shorter: a die put down that low pushed the one
            # below off the pad)
            await p.hold_align(
                grasp,
                _fixed(below + (1.0 + HOVER_EDGES) * ups),
                step="to_tower",
                die=label,
                tries=6,
            )
            await p.hold_align(
                grasp,
                _fixed(below + (1.0 + _RELEASE_CLEARANCE_EDGES) * ups),
                step="put_down",
                die=label,
            )
        released = p.held(grasp, await p.find_gripper())
        await p.release()
        placed.append(PlacedReport(die=label, level=level))
        carried = die
        # straight up, relative to where the gripper is (whatever its orientation)
        cleared = p.held(grasp, await p.find_gripper()) + HOVER_EDGES * ups
        await p.hold_align(grasp, _fixed(cleared), step="clear", die=label, tries=2)
    return StackResult(moves=p.moves, grasps=p.grasps, placed=placed, count=len(placed))

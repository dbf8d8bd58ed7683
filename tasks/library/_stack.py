"""Pick dice and stack them on a taught place: the body of ``pick_place`` and ``dice_tower``.

The operator teaches two poses: ``grasp`` at one die (``{"object": "dice"}``) and ``place``
(an absolute pose, holding nothing, at the height where a held die rests on the pad).
Everything else comes from the images (thesis §3.2, §4.4, Fig. 4.15 and 4.17): for each die

    approach   high above the die, then hover HOVER_EDGES die edges above it, then descend
               onto it: each an alignment of the held die's image point with the die's
               (re-measured after every step), by moves that keep the tool's world
               orientation (Primitives.hold_align; the reach is checked first)
    turn       the die's yaw (mod 90°, corrected for the line of sight) by the flange joint
    grip       then turn back and lift straight up
    to_place   level 0: the taught place (hover, then down, on the servo);
               level n: where the die below was let go, one edge higher (hover, then down
               to a small clearance): the die below is partly hidden from the cameras by
               the gripper above it, and a released die falls straight
    release    open, lift straight up, check that the die just placed is seen there.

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
    """At submission: a calibration, a grasp taught at a die and a taught place."""
    if runtime.store.active_calibration() is None:
        raise NotCalibrated("the job servos on the Jacobian: calibrate the cell first")
    TaughtGrasp.load(runtime, params.grasp)
    rec = runtime.store.get_target(params.place)
    if rec is None:
        raise TargetUnknown(f"there is no taught target named {params.place!r}", name=params.place)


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
    place = taught_goal(place_rec, runtime._active_calibration()).points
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
            hover, f"{d.label} ({d.color})", held_at=(grasp, (await p.above(d, HOVER_EDGES))([]))
        )
    placed: list[PlacedReport] = []
    top: np.ndarray | None = None  # (k, 2) px: where the tower's top die was let go
    for level, die in enumerate(chosen):
        label = die.label
        hover = p.determine_affine_transformation(gripper, die, grasp, above_edges=HOVER_EDGES)
        await p.check_reach(
            hover, f"{label} ({die.color})", held_at=(grasp, (await p.above(die, HOVER_EDGES))([]))
        )
        # Every move near a die holds the tool's world orientation (vertical, at the taught
        # yaw): see HOLD_DIRECTIONS. Approach high, hover, measure again, descend.
        await p.hold_align(
            grasp, await p.above(die, 2 * HOVER_EDGES), step="approach", die=label, tries=6
        )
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
        ups = await p.up(die)
        lifted = p.held(grasp, await p.find_gripper(), seen=True) + HOVER_EDGES * ups
        await p.hold_align(grasp, _fixed(lifted), step="lift", die=label, tries=2)
        if top is None:
            await p.move(
                None,
                place,
                params.approach_s,
                via=[place + HOVER_EDGES * ups[:, None, :]],
                step="to_place",
                die=label,
            )
        else:
            # onto the die below: where it was let go, one edge (and a clearance) higher;
            # the die's own image there is partly hidden by the gripper above it
            await p.hold_align(
                grasp, _fixed(top + (1.0 + HOVER_EDGES) * ups), step="to_tower", die=label, tries=6
            )
            await p.hold_align(
                grasp,
                _fixed(top + (1.0 + _RELEASE_CLEARANCE_EDGES) * ups),
                step="put_down",
                die=label,
            )
        top = p.held(grasp, await p.find_gripper(), seen=True)
        await p.release()
        placed.append(PlacedReport(die=label, level=level))
        cleared = top + HOVER_EDGES * ups
        await p.hold_align(grasp, _fixed(cleared), step="clear", die=label, tries=2)
        if level + 1 < count:
            progress("find_tower")
            tops = _near(await p.find_dice(), at_place, cams, 2.0 + 1.5 * (level + 1))
            if not tops:
                raise ObjectNotFound(
                    f"the die just placed ({label}) is not found on the place",
                    die=label,
                )
    return StackResult(moves=p.moves, grasps=p.grasps, placed=placed, count=len(placed))

"""From inspection targets to a motion plan: IK per target, policy, trajectory.

A move between two targets that would collide goes via retreat poses (backed off along
the optical axis and up) when that is free; the plan's trajectory holds those via poses
(target index -1) and the service executes them. Policy for targets that are unreachable
or collide: "skip" leaves them out of the
trajectory (the plan still lists each with its reason); "abort" makes a plan with an
empty trajectory that the service refuses to execute. Either way a target that failed
is never visited.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from itertools import pairwise

import numpy as np

from common import messages as m
from common.geometry import matrix_to_pose7, pose7_to_matrix
from common.robot import CAMERA_FRAME, reconfigured
from services.motion.collision import CollisionChecker
from services.motion.ik import IkResult, IkSolver
from services.motion.trajectory import Limits, Trajectory, build_trajectory

log = logging.getLogger("motion")

PLAN_SAMPLE_HZ = 10.0  # the plan's sampled trajectory is for display; execution re-times
# Retreats tried in turn when a direct move would collide: back-off along the optical
# axis and up (m). The farther one clears a move that swings the wrist over a body
# (a reconfiguration above a free-form part) where the nearer one still touches it.
RETREATS = ((0.15, 0.10), (0.25, 0.20))


@dataclass
class Planned:
    message: m.MotionPlan
    ik: IkResult
    trajectory: Trajectory | None  # None: the policy aborts this plan


def unreachable_summary(ik: IkResult, limit: int = 5) -> str:
    bad = np.flatnonzero(~ik.reachable)
    shown = "; ".join(f"#{i}: {ik.reasons[i]}" for i in bad[:limit])
    more = f"; and {len(bad) - limit} more" if len(bad) > limit else ""
    return f"{len(bad)} of {len(ik)} targets unreachable ({shown}{more})"


# At most this many reconfigurations are tried per plan, each an IK solve over the rest of
# its profile: a bound on the planning time (the wave sheet's plan has 15).
BRANCH_TRIES = 64


def choose_branches(solver: IkSolver, poses: np.ndarray, ik: IkResult, frame: str,
                    free_roll: bool, profile_ids: np.ndarray | None = None) -> int:
    """Move wrist reconfigurations out of the profiles, in place; returns how many moved.

    The IK solves targets in path order, each seeded from the previous solution, so where
    that branch runs out (a joint limit, a collision) the next target is reached on
    another branch and the arm swings through a far configuration between neighbours.
    Solving the targets before such a jump backwards, seeded from the new branch, puts
    the earlier targets on it too. The new solutions are kept when they reach back to the
    start of its profile (the reconfiguration then happens between profiles, or on the
    approach) with every one of those targets still reachable. Each reconfiguration is
    tried once, in path order, up to BRANCH_TRIES.
    """
    profiles = np.zeros(len(ik), np.int64) if profile_ids is None else np.asarray(profile_ids)
    axes = pose7_to_matrix(poses)[:, :3, 2]
    tried: set[int] = set()
    moved = 0
    while len(tried) < BRANCH_TRIES:
        visited = np.flatnonzero(ik.reachable)
        if len(visited) < 2:
            break
        a, b = visited[:-1], visited[1:]
        jumps = reconfigured(ik.q[a], ik.q[b], axes[a], axes[b])
        bad = [k for k in np.flatnonzero(jumps & (profiles[b] == profiles[a]))
               if int(visited[k + 1]) not in tried]
        if not bad:
            break
        k = bad[0]
        after = int(visited[k + 1])
        tried.add(after)
        before = visited[:k + 1][::-1]  # nearest first
        earlier = before[np.cumprod(profiles[before] == profiles[after]).astype(bool)]
        back = solver.solve_path(poses[earlier], frame, ik.q[after], free_roll)
        # the whole rest of the profile on the new branch, never half of it (which would
        # only move the jump), and no new reconfiguration on the way
        chain, q_chain = np.r_[earlier[::-1], after], np.vstack([back.q[::-1], ik.q[after]])
        if not back.reachable.all() or reconfigured(q_chain[:-1], q_chain[1:],
                                                    axes[chain[:-1]], axes[chain[1:]]).any():
            continue
        for n, t in enumerate(earlier):
            ik.q[t] = back.q[n]
            ik.position_error_mm[t] = back.position_error_mm[n]
            ik.orientation_error_deg[t] = back.orientation_error_deg[n]
            ik.roll_deg[t] = back.roll_deg[n]
            ik.iterations[t] += back.iterations[n]
        moved += 1
    return moved


def drop_lone_reconfigurations(ik: IkResult, poses: np.ndarray,
                               profile_ids: np.ndarray | None) -> int:
    """Mark unreachable, with the reason, each target that its profile reaches only through
    a wrist reconfiguration while the profile on its other side goes on without one: its
    neighbours in the profile (before and after it, or the two on its one side at an end)
    reach each other without one (`reconfigured`), and it lies farther from them. Such a
    target (one normal turned past what the branch reaches, at a sharp edge) would swing
    the arm through a far configuration and back between neighbours. Returns how many."""
    if profile_ids is None:
        return 0
    visited = np.flatnonzero(ik.reachable)
    if len(visited) < 3:
        return 0
    q, profile = ik.q[visited], np.asarray(profile_ids)[visited]
    axes = pose7_to_matrix(np.asarray(poses, dtype=float)[visited])[:, :3, 2]

    def far(a: np.ndarray, b: np.ndarray) -> np.ndarray:  # a reconfiguration from a to b
        return reconfigured(q[a], q[b], axes[a], axes[b])

    k = np.arange(1, len(visited) - 1)
    before = profile[k - 1] == profile[k]
    after = profile[k + 1] == profile[k]
    lone = np.zeros(len(visited), dtype=bool)
    lone[k] = before & after & far(k - 1, k) & far(k, k + 1) & ~far(k - 1, k + 1)
    # at a profile's end, its two neighbours on the one side reach each other
    starts = np.r_[True, profile[1:] != profile[:-1]]
    ends = np.r_[profile[1:] != profile[:-1], True]
    end = np.flatnonzero(ends)
    end = end[end >= 2]
    end = end[(profile[end - 2] == profile[end]) & (profile[end - 1] == profile[end])]
    lone[end[far(end - 1, end) & ~far(end - 2, end - 1)]] = True
    start = np.flatnonzero(starts)
    start = start[start < len(visited) - 2]
    start = start[(profile[start + 2] == profile[start]) & (profile[start + 1] == profile[start])]
    lone[start[far(start, start + 1) & ~far(start + 1, start + 2)]] = True
    for n in np.flatnonzero(lone):
        neighbour = n - 1 if n > 0 and profile[n - 1] == profile[n] else n + 1
        ik.reachable[visited[n]] = False
        ik.reasons[visited[n]] = (
            f"reconfiguration: reached only on another IK branch than its profile's "
            f"neighbours ({float(np.abs(q[n] - q[neighbour]).max()):.2f} rad from target "
            f"{int(visited[neighbour])}), which reach each other without one")
    return int(lone.sum())


def _drop_colliding_moves(solver: IkSolver, ik: IkResult, q_start: np.ndarray
                          ) -> dict[int, np.ndarray]:
    """Check the move into each target from the previous visited one (the first from the
    start); a move that collides goes via retreat poses (`route`), else the target is
    marked unreachable with the reason and the next one is reached from the one before.
    Returns the via poses per target whose move needs them."""
    checker = solver.collision
    previous, vias = q_start, {}
    for i in np.flatnonzero(ik.reachable):
        waypoints, reason = route(solver, checker, previous, ik.q[i])
        if reason:
            ik.reachable[i] = False
            what = "approach from the start" if previous is q_start else \
                "move from the previous target"
            ik.reasons[i] = f"{what} collides, also via retreat poses: {reason}"
            continue
        if len(waypoints) > 1:
            vias[int(i)] = waypoints[:-1]
        previous = ik.q[i]
    return vias


def plan_path(solver: IkSolver, request_id: str, poses: np.ndarray, q_start: np.ndarray,
              limits: Limits, frame: str = "camera", free_roll: bool = False,
              policy: str = "skip", dwell_s: float = 0.0,
              profile_ids: np.ndarray | None = None) -> Planned:
    if policy not in ("skip", "abort"):
        raise ValueError(f"unreachable policy must be skip or abort, got {policy!r}")
    t0 = time.perf_counter()
    ik = solver.solve_path(poses, frame, q_start, free_roll)
    moved = choose_branches(solver, np.asarray(poses, dtype=float), ik, frame, free_roll,
                            profile_ids)
    if moved:
        log.info("moved %d wrist reconfiguration(s) out of the profiles", moved)
    lone = drop_lone_reconfigurations(ik, poses, profile_ids)
    if lone:
        log.info("%d target(s) reachable only through a reconfiguration inside a profile: "
                 "left out, each with its reason", lone)
    t_ik = time.perf_counter()
    vias: dict[int, np.ndarray] = {}
    if solver.collision is not None:
        vias = _drop_colliding_moves(solver, ik, q_start)
    reach = np.flatnonzero(ik.reachable)
    trajectory: Trajectory | None = None
    if policy == "skip" or len(reach) == len(ik):
        legs = [np.vstack([vias.get(int(i), np.empty((0, 7))), ik.q[i][None]]) for i in reach]
        ids = [np.r_[np.full(len(leg) - 1, -1), i] for leg, i in zip(legs, reach)]
        trajectory = build_trajectory(q_start, np.vstack(legs) if legs else np.empty((0, 7)),
                                      limits, dwell_s,
                                      target_ids=np.concatenate(ids).astype(int) if ids
                                      else np.zeros(0, int))
    if trajectory is not None and len(reach):
        times, samples, _ = trajectory.sample_uniform(PLAN_SAMPLE_HZ)
        target_times = trajectory.target_times
        jump, cycle = trajectory.max_joint_jump_rad, trajectory.cycle_time_s
    else:
        times, samples = np.zeros(0), np.zeros((0, 7))
        target_times, jump, cycle = np.zeros(0), 0.0, 0.0
    timings = dict(ik.timings_ms)
    timings["trajectory"] = (time.perf_counter() - t_ik) * 1e3
    timings["total"] = (time.perf_counter() - t0) * 1e3
    message = m.MotionPlan(
        request_id=request_id, frame=frame, q=ik.q, reachable=ik.reachable,
        reasons=list(ik.reasons), position_error_mm=ik.position_error_mm,
        orientation_error_deg=ik.orientation_error_deg, iterations=ik.iterations,
        times=times, trajectory=samples, target_times=target_times,
        max_joint_jump_rad=jump, cycle_time_s=cycle, free_roll=free_roll, policy=policy,
        timings_ms=timings)
    return Planned(message, ik, trajectory)


def retreat(solver: IkSolver, q: np.ndarray, back_m: float, up_m: float) -> np.ndarray | None:
    """The arm backed off along the camera's optical axis by `back_m` and up by `up_m`,
    by IK from `q`."""
    T = solver.model.fk(q, CAMERA_FRAME)
    T_back = T.copy()
    T_back[:3, 3] -= T[:3, 2] * back_m
    T_back[2, 3] += up_m
    result = solver.solve_path(matrix_to_pose7(T_back)[None], "camera", q, True)
    return result.q[0] if result.reachable[0] else None


def route(solver: IkSolver, checker: CollisionChecker, q_from: np.ndarray,
          q_to: np.ndarray) -> tuple[np.ndarray, str]:
    """Collision-free waypoints from q_from to q_to (ending at q_to): the direct move,
    else via a retreat (the nearer of `RETREATS` first) from the start, the goal, or
    both; or the direct move's reason."""
    reason = checker.segment_reason(q_from, q_to)
    if not reason:
        return q_to[None], ""
    for back_m, up_m in RETREATS:
        back_from = retreat(solver, q_from, back_m, up_m)
        back_to = retreat(solver, q_to, back_m, up_m)
        for via in ([back_from], [back_to], [back_from, back_to]):
            if any(v is None for v in via):
                continue
            chain = [q_from, *via, q_to]
            if not any(checker.segment_reason(a, b) for a, b in pairwise(chain)):
                log.info("direct move collides (%s); going via %d retreat pose(s) %.2f m "
                         "back", reason, len(via), back_m)
                return np.array([*via, q_to]), ""
    return np.empty((0, 7)), reason

"""Fleets as data: a formation described by its shape, expanded into followers (numpy only, no ROS).

A shape places N followers at *slots* in the leader's frame (x forward, y to the left, metres, relative to
the leader's axle, every robot with the leader's heading), gives each a parent, and derives from the slots
what the laws need: the separation L and bearing psi (radians) of each follower with respect to its parent,
and an initial pose (the slot in the world, plus a seeded perturbation).

Shapes (spacing s; robots numbered 1..N, the leader is 0):
* `column`: single file behind the leader, s apart; each follows the one ahead.
* `line`: abreast of the leader, s apart, alternately on its right and its left; each follows its inner
  neighbour (the leader for the first two).
* `V` (also `wedge`): two arms behind the leader, at `angle` from straight back, s apart along each arm,
  alternately right and left; each follows the one ahead on its arm.
* `tree`: parents first, breadth first: each robot of depth k gets `branching` children (an integer, or a
  list with one entry per depth, the last one repeated) until N are placed.  Depth k is k s behind the
  leader; laterally the tree is drawn tidy: the leaves (in depth-first order) s apart, every parent centred
  over its children, so no two robots of one depth are closer than s and no edges cross.

The slot geometry is exact for the laws' offset point (core.formation): follower j's desired offset point
is P_j^d = p_i + L h(th_i + psi) and its own is P_j = p_j + d h(th_j), so with every heading equal to the
leader's, L h(psi) = slot_j - slot_i + (d, 0): a follower started on its slot has no formation error.

Initial poses: slot (rotated and moved to the leader's pose), plus independent uniform offsets within
+-`position` [m] on x and y and +-`heading` [rad], drawn from numpy's PCG64 seeded with `seed`, row k for
robot k, so that a larger N leaves the first robots' poses unchanged.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

SHAPES = ('line', 'column', 'V', 'wedge', 'tree')


class ShapeError(ValueError):
    """A shape that cannot be generated; `field` names its key (e.g. 'spacing')."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class Member:
    """One generated follower."""
    name: str
    parent: str
    separation: float                      # L [m]
    bearing: float                         # psi [rad] in [0, 2 pi), counter-clockwise from the parent's heading
    pose: tuple[float, float, float]       # initial x [m], y [m], heading [rad]
    slot: tuple[float, float]              # (forward, left) [m] from the leader's axle, in the leader's frame
    depth: int                             # edges from the leader


def _branching(branching, depth: int) -> int:
    if isinstance(branching, int):
        return branching
    return branching[min(depth, len(branching) - 1)]


def tree_parents(count: int, branching) -> list[int]:
    """Parent index of robots 1..count (0 is the leader), breadth first; `branching`: int or per-depth list."""
    if any(_branching(branching, d) < 1 for d in range(1 if isinstance(branching, int) else len(branching))):
        raise ShapeError('branching', f'every entry must be at least 1, got {branching!r}')
    parents, depths = [], [0]
    level, k = [0], 1
    while k <= count:
        nxt = []
        for p in level:
            for _ in range(_branching(branching, depths[p])):
                if k > count:
                    break
                parents.append(p)
                depths.append(depths[p] + 1)
                nxt.append(k)
                k += 1
        level = nxt
    return parents


def layout(shape: str, count: int, spacing: float, angle: float = math.radians(45.0),
           branching=2) -> tuple[list[int], np.ndarray]:
    """(parents, slots): the parent index of robots 1..count (0 = leader) and the (count + 1, 2) slots,
    row 0 the leader's (0, 0).  `angle` [rad] is the V's, from straight back."""
    n = count + 1
    slots = np.zeros((n, 2))
    if shape == 'column':
        parents = list(range(count))
        slots[1:, 0] = -spacing * np.arange(1, n)
        return parents, slots
    if shape in ('line', 'V', 'wedge'):
        k = np.arange(1, n)
        rank = (k + 1) // 2                     # position along the arm: 1, 1, 2, 2, ...
        side = np.where(k % 2 == 1, -1.0, 1.0)  # odd: right (y < 0), even: left
        parents = [0 if i <= 2 else i - 2 for i in range(1, n)]
        if shape == 'line':
            slots[1:, 1] = side * spacing * rank
        else:
            slots[1:, 0] = -spacing * rank * math.cos(angle)
            slots[1:, 1] = side * spacing * rank * math.sin(angle)
        return parents, slots
    if shape == 'tree':
        parents = tree_parents(count, branching)
        children: list[list[int]] = [[] for _ in range(n)]
        depth = [0] * n
        for i, p in enumerate(parents, start=1):
            children[p].append(i)
            depth[i] = depth[p] + 1
        lateral = np.zeros(n)                   # tidy drawing in leaf units, growing to the left (+y)
        next_leaf = 0
        stack = [(0, False)]                    # iterative post-order (a deep tree must not recurse)
        while stack:
            node, done = stack.pop()
            if not children[node]:
                lateral[node] = next_leaf
                next_leaf += 1
            elif done:
                lateral[node] = 0.5 * (lateral[children[node][0]] + lateral[children[node][-1]])
            else:
                stack.append((node, True))
                stack.extend((c, False) for c in reversed(children[node]))
        slots[:, 0] = -spacing * np.asarray(depth, dtype=float)
        slots[:, 1] = spacing * (lateral - lateral[0])     # the first child on the right (y < 0)
        return parents, slots
    raise ShapeError('shape', f"unknown shape {shape!r}; one of {', '.join(SHAPES)}")


def generate(shape: str, count: int, spacing: float, *, leader: str, leader_pose, offset: float,
             names: list[str], angle: float = math.radians(45.0), branching=2, position: float = 0.0,
             heading: float = 0.0, seed: int = 1) -> list[Member]:
    """The followers of `shape` behind `leader` at `leader_pose` (x, y, th [rad]), parents first.

    `offset`: the laws' d [m]; `names`: the followers' names, robot 1 first; `position` [m], `heading` [rad]:
    the half-widths of the uniform perturbation of the initial poses, drawn with `seed`."""
    if count < 1:
        raise ShapeError('count', f'must be at least 1, got {count}')
    if len(names) != count:
        raise ValueError(f'{len(names)} names for {count} followers')
    parents, slots = layout(shape, count, spacing, angle, branching)
    depth = [0] * (count + 1)
    for i, p in enumerate(parents, start=1):
        depth[i] = depth[p] + 1
    rel = slots[1:] - slots[parents] + np.array([offset, 0.0])
    sep = np.hypot(rel[:, 0], rel[:, 1])
    bad = np.flatnonzero(sep <= 0.0)       # (a tiny one is refused by the controller's own range)
    if bad.size:
        i = int(bad[0])
        raise ShapeError('spacing', f'{spacing:g} m puts {names[i]} on its parent: its offset point (controller.'
                         f'offset {offset:g} m ahead of its axle) would be its target; choose a spacing other '
                         f'than {offset:g} m')
    bearing = np.mod(np.arctan2(rel[:, 1], rel[:, 0]), 2.0 * math.pi)
    x0, y0, th0 = (float(v) for v in leader_pose)
    c, s = math.cos(th0), math.sin(th0)
    world_x = x0 + c * slots[1:, 0] - s * slots[1:, 1]
    world_y = y0 + s * slots[1:, 0] + c * slots[1:, 1]
    jitter = np.random.Generator(np.random.PCG64(seed)).uniform(-1.0, 1.0, size=(count, 3))
    world = np.column_stack([world_x + position * jitter[:, 0], world_y + position * jitter[:, 1],
                             th0 + heading * jitter[:, 2]])
    everyone = [leader] + list(names)
    return [Member(names[i], everyone[parents[i]], float(sep[i]), float(bearing[i]),
                   (float(world[i, 0]), float(world[i, 1]), float(world[i, 2])),
                   (float(slots[i + 1, 0]), float(slots[i + 1, 1])), depth[i + 1])
            for i in range(count)]


def tree_count(branching, depth: int) -> int:
    """Followers of a full tree `depth` deep (the count that fills depth `depth` exactly)."""
    total, width = 0, 1
    for k in range(depth):
        width *= _branching(branching, k)
        total += width
    return total

"""The formation digraph: who listens to whom (paper section 4.2, Assumption 4).

Each follower has exactly one parent; the leader has none.  A valid digraph is a tree rooted at the leader:
exactly one leader, every parent exists, no cycles, and every follower reachable from the leader.
"""
from __future__ import annotations

import numpy as np


class GraphError(ValueError):
    """An invalid digraph; `field` names the scenario field at fault."""

    def __init__(self, field: str, message: str):
        super().__init__(message)
        self.field = field


class FormationGraph:
    """A validated leader-rooted tree.  `parents` maps follower name -> parent name."""

    def __init__(self, leader: str, parents: dict[str, str]):
        self.leader = leader
        self.parents = dict(parents)
        self._validate()
        self.order = self._topological_order()

    def _validate(self) -> None:
        known = {self.leader, *self.parents}
        for i, (child, parent) in enumerate(self.parents.items()):
            if child == self.leader:
                raise GraphError(f'followers[{i}].name', f"'{child}' is the leader's name; a follower "
                                 'needs its own name')
            if parent not in known:
                raise GraphError(f'followers[{i}].parent', f"unknown parent '{parent}' (robots: "
                                 f"{', '.join(sorted(known))})")
            if parent == child:
                raise GraphError(f'followers[{i}].parent', f"'{child}' cannot be its own parent")
        rooted = {self.leader}                 # robots known to reach the leader: each walk is O(new robots)
        for i, child in enumerate(self.parents):
            path, on_path = [], set()
            node = child
            while node not in rooted:
                if node in on_path:
                    loop = path[path.index(node):] + [node]
                    raise GraphError(f'followers[{i}].parent', f"cycle in the digraph: {' -> '.join(loop)}; "
                                     'every follower must reach the leader')
                path.append(node)
                on_path.add(node)
                node = self.parents[node]
            rooted.update(path)

    def _topological_order(self) -> list[str]:
        """Followers ordered parents first (breadth-first from the leader)."""
        kids: dict[str, list[str]] = {}
        for c, q in self.parents.items():
            kids.setdefault(q, []).append(c)
        order, frontier = [], [self.leader]
        while frontier:
            nxt = []
            for p in frontier:
                order.extend(kids.get(p, []))
                nxt.extend(kids.get(p, []))
            frontier = nxt
        return order

    @property
    def robots(self) -> list[str]:
        return [self.leader] + self.order

    def children(self, name: str) -> list[str]:
        return [c for c, p in self.parents.items() if p == name]

    def depth(self, name: str) -> int:
        d = 0
        while name != self.leader:
            name, d = self.parents[name], d + 1
        return d

    def adjacency(self) -> np.ndarray:
        """Adjacency matrix A of section 4.2, robots ordered as `robots`: a_ij = 1 when j is i's parent.

        (Row i lists whom robot i listens to, the convention of "a_ij = 1 if (j, i) in E"; the paper's
        printed matrix is its transpose.)
        """
        names = self.robots
        index = {n: k for k, n in enumerate(names)}
        a = np.zeros((len(names), len(names)), dtype=int)
        for child, parent in self.parents.items():
            a[index[child], index[parent]] = 1
        return a

    def laplacian(self) -> np.ndarray:
        a = self.adjacency()
        return np.diag(a.sum(axis=1)) - a

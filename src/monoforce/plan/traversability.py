"""Traversability from physics rollouts: a per-cell cost map and the best path to a goal.

The physics engine is used as the paper suggests ("a node expansion model in
any planner ... or a traversability predictor by thresholding the maximum roll
and pitch"):

**Motion primitives.** A primitive is a short control sequence (knots of
``control_dt`` s): constant-curvature arcs ``(v, omega)`` for ``duration`` s
and turns in place (:func:`control_fan`), optionally two-segment
combinations (:func:`control_lattice`).

**Cost map** (:func:`traversability_map`). Start poses are laid on a lattice
over the map (every ``stride`` m, ``n_headings`` headings); from each, the
robot is placed at rest on the terrain and every primitive is simulated, all
in one batched call per chunk. Every simulated step gives a *danger* value
(:func:`monoforce.plan.costs.step_costs`: roll/pitch relative to their
limits, contact-force peaks relative to the weight, flip-over); steps are
binned by the cell of the robot's base_link position. A cell's *expected*
cost is the mean danger of all steps in it, its *worst* cost the maximum;
``untraversable`` is the fraction of those steps beyond a limit (roll,
pitch, force or flipped). Cells under the robot's footprint at a rollout's
first untraversable step (the wall it pushed against, the ledge it tipped
over) that no robot's base_link reached in a normal state take that step's
danger and count as untraversable (``blocked``): an obstacle too thin or
steep to stand on is costly, not unknown. Cells nothing touched are NaN
(unknown). Steps
in the first ``settle`` s after placing the robot are not binned (the robot
drops onto the terrain from its placement pose), nor the steps of a rollout
after its first untraversable step (a robot tumbling off a wall top would
otherwise mark the flat ground where it lands as dangerous): a cell's cost is
what happens to a robot that *arrives there in a normal state*.

**Best path** (:func:`plan_path`). A kinodynamic (hybrid) A*: nodes are full
physics states, edges are primitives simulated from them. A node's cost ``g``
accumulates ``duration + w_danger * integral(danger) dt`` of its segments;
segments that flip, leave the map or (``prune_untraversable``) exceed a limit
are discarded. The heuristic is ``heuristic_weight * distance / v_max``.
Nodes are merged per lattice bin (``bin_size`` m x ``yaw_bins``), keeping
the lowest ``g``. Expansion is batched: the ``batch_nodes`` best open nodes
are expanded together, ``batch_nodes * len(primitives)`` rollouts in one
``simulate`` call. The search ends at the first goal node (within
``goal_tolerance``) once no open node can beat it, or after
``max_expansions``, returning the node closest to the goal then.
"""
from __future__ import annotations

import heapq
import math
import time
from dataclasses import dataclass, field

import torch

from ..errors import ShapeError
from ..geometry.grid import GridSpec
from .costs import CostConfig, step_costs
from .model import PhysicsModel


# --------------------------------------------------------------------------------------------
# control primitives


def control_fan(
    speeds=(0.6,),
    yaw_rates=(-0.8, -0.4, 0.0, 0.4, 0.8),
    duration: float = 1.0,
    control_dt: float = 0.25,
    turn_in_place: float = 0.8,
    dtype=torch.float32,
) -> torch.Tensor:
    """Constant-(v, omega) primitives ``[M, Tk, 2]`` (m/s, rad/s), ``Tk = duration / control_dt``.

    ``M = len(speeds) * len(yaw_rates)`` arcs, plus two turns in place
    (``v = 0, omega = +-turn_in_place``) when ``turn_in_place > 0``.
    """
    Tk = max(1, int(round(duration / control_dt)))
    pairs = [(v, w) for v in speeds for w in yaw_rates]
    if turn_in_place > 0:
        pairs += [(0.0, turn_in_place), (0.0, -turn_in_place)]
    u = torch.tensor(pairs, dtype=dtype)  # [M, 2]
    return u[:, None, :].expand(-1, Tk, -1).clone()


def control_lattice(first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
    """All two-segment sequences: ``first [M1, T1, 2]`` then ``second [M2, T2, 2]`` -> ``[M1*M2, T1+T2, 2]``."""
    M1, M2 = first.shape[0], second.shape[0]
    a = first[:, None].expand(M1, M2, *first.shape[1:])
    b = second[None].expand(M1, M2, *second.shape[1:])
    return torch.cat([a, b], 2).reshape(M1 * M2, first.shape[1] + second.shape[1], 2)


# --------------------------------------------------------------------------------------------
# cost map accumulation


@dataclass
class CostMap:
    """Per-cell traversability, ``[H, W]`` each (grid convention of ``GridSpec``; NaN = unknown).

    Attributes:
        expected: mean danger of the simulated steps whose base_link lies in the cell.
        worst: maximum danger of those steps.
        untraversable: fraction of those steps beyond a limit (roll/pitch/force/flip).
        count: number of steps binned (0 = never visited).
        grid: the grid.
        blocked: number of footprint samples of first-untraversable steps in the cell; cells with
            ``count == 0`` and ``blocked > 0`` carry that danger (mean, max) and ``untraversable = 1``.
    """

    expected: torch.Tensor
    worst: torch.Tensor
    untraversable: torch.Tensor
    count: torch.Tensor
    grid: GridSpec
    blocked: torch.Tensor | None = None

    @property
    def known(self) -> torch.Tensor:
        """``[H, W]`` bool: cells with a cost (visited, or blocked by an obstacle)."""
        return ~torch.isnan(self.expected)

    def cost(self, mode: str = "expected") -> torch.Tensor:
        """The map a planner should use: ``expected`` (default), ``worst`` or ``untraversable``."""
        return {"expected": self.expected, "worst": self.worst, "untraversable": self.untraversable}[mode]


class CostMapAccumulator:
    """Bins per-step danger values into cells (sum, max, untraversable count, visit count)."""

    def __init__(self, grid: GridSpec, dtype=torch.float32):
        n = grid.size
        self.grid = grid
        self.sum = torch.zeros(n * n, dtype=torch.float64)
        self.max = torch.full((n * n,), -math.inf, dtype=torch.float64)
        self.bad = torch.zeros(n * n, dtype=torch.float64)
        self.count = torch.zeros(n * n, dtype=torch.float64)
        self.block_sum = torch.zeros(n * n, dtype=torch.float64)
        self.block_max = torch.full((n * n,), -math.inf, dtype=torch.float64)
        self.blocked = torch.zeros(n * n, dtype=torch.float64)
        self.dtype = dtype

    def _cells(self, xy: torch.Tensor):
        i, j = self.grid.xy_to_cell(xy[:, 0], xy[:, 1])
        inside = (i >= 0) & (i < self.grid.size) & (j >= 0) & (j < self.grid.size)
        return i * self.grid.size + j, inside

    def add_blocked(self, footprint_xy: torch.Tensor, danger: torch.Tensor) -> None:
        """Footprint samples ``footprint_xy [K, P, 2]`` m of ``K`` first-untraversable steps with their
        ``danger [K]``."""
        K, P = footprint_xy.shape[:2]
        xy = footprint_xy.detach().reshape(-1, 2).cpu()
        d = danger.detach().cpu().double().reshape(K, 1).expand(K, P).reshape(-1)
        idx, ok = self._cells(xy)
        ok &= torch.isfinite(d)
        idx = idx[ok]
        self.block_sum.index_add_(0, idx, d[ok])
        self.blocked.index_add_(0, idx, torch.ones_like(d[ok]))
        self.block_max.scatter_reduce_(0, idx, d[ok], reduce="amax")

    def merge(self, other: "CostMapAccumulator") -> None:
        """Add another accumulator's sums over the same grid (e.g. the search's into a dense map's)."""
        for name in ("sum", "bad", "count", "block_sum", "blocked"):
            getattr(self, name).add_(getattr(other, name))
        self.max = torch.maximum(self.max, other.max)
        self.block_max = torch.maximum(self.block_max, other.block_max)

    def add(self, xy: torch.Tensor, danger: torch.Tensor, untraversable: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        """Add steps: ``xy [..., 2]`` m, ``danger [...]``, ``untraversable [...]`` bool, ``mask [...]`` bool (True = use)."""
        xy = xy.detach().reshape(-1, 2).cpu()
        danger = danger.detach().reshape(-1).cpu().double()
        bad = untraversable.detach().reshape(-1).cpu().double()
        idx, ok = self._cells(xy)
        ok &= torch.isfinite(danger)
        if mask is not None:
            ok &= mask.detach().reshape(-1).cpu().bool()
        idx = idx[ok]
        self.sum.index_add_(0, idx, danger[ok])
        self.bad.index_add_(0, idx, bad[ok])
        self.count.index_add_(0, idx, torch.ones_like(danger[ok]))
        self.max.scatter_reduce_(0, idx, danger[ok], reduce="amax")

    def result(self) -> CostMap:
        n = self.grid.size
        c = self.count
        seen = c > 0
        blocked = ~seen & (self.blocked > 0)
        nan = torch.full_like(c, math.nan)
        expected = torch.where(seen, self.sum / c.clamp_min(1), nan)
        worst = torch.where(seen, self.max, nan)
        bad = torch.where(seen, self.bad / c.clamp_min(1), nan)
        expected = torch.where(blocked, self.block_sum / self.blocked.clamp_min(1), expected)
        worst = torch.where(blocked, self.block_max, worst)
        bad = torch.where(blocked, torch.ones_like(bad), bad)
        f = lambda t: t.reshape(n, n).to(self.dtype)  # noqa: E731
        return CostMap(f(expected), f(worst), f(bad), c.reshape(n, n).long(), self.grid,
                       self.blocked.reshape(n, n).long())


# --------------------------------------------------------------------------------------------
# dense cost map from a lattice of start poses


@dataclass
class MapConfig:
    """Settings of :func:`traversability_map`.

    Attributes:
        stride: spacing of start positions, m.
        n_headings: start headings per position (evenly over 2 pi).
        margin: keep start positions this far inside the map edge, m.
        primitives: ``[M, Tk, 2]`` control knots; default ``control_fan(duration=1.5)``.
        control_dt: duration of one knot, s.
        settle: seconds after placement that are not binned, s.
        chunk: rollouts per ``simulate`` call (bounds memory).
        use_contact_forces: include contact-force peaks (needs ``contact_forces`` from the engine).
    """

    stride: float = 0.8
    n_headings: int = 4
    margin: float = 0.6
    primitives: torch.Tensor | None = None
    control_dt: float = 0.25
    settle: float = 0.3
    chunk: int = 512
    use_contact_forces: bool = True
    costs: CostConfig = field(default_factory=CostConfig)


def start_lattice(grid: GridSpec, stride: float, n_headings: int, margin: float, dtype=torch.float32):
    """Start poses over the map: ``xy [S, 2]`` m and ``yaw [S]`` rad."""
    h = grid.half_length - margin
    n = max(1, int(math.floor(2 * h / stride)) + 1)
    c = torch.linspace(-h, h, n, dtype=dtype) if n > 1 else torch.zeros(1, dtype=dtype)
    gx, gy = torch.meshgrid(c, c, indexing="ij")
    yaw = torch.arange(n_headings, dtype=dtype) * (2 * math.pi / n_headings)
    xy = torch.stack([gx.reshape(-1), gy.reshape(-1)], -1)
    xy = xy[:, None, :].expand(-1, n_headings, -1).reshape(-1, 2)
    yaw = yaw[None, :].expand(n * n, -1).reshape(-1)
    return xy, yaw


def _add_first_bad_footprints(acc: CostMapAccumulator, model: PhysicsModel, ro, danger, first_bad) -> None:
    """Bin the robot's contact points (xy) at each rollout's first untraversable step ``first_bad [K, T]``
    (at most one True per row) as blocked cells."""
    k, t = torch.nonzero(first_bad, as_tuple=True)
    if k.numel() == 0:
        return
    pts = model.robot.points.to(ro.x)  # [N, 3] base_link
    world = ro.x[k, t][:, None, :] + torch.matmul(pts, ro.R[k, t].transpose(-1, -2))  # [K', N, 3]
    acc.add_blocked(world[..., :2], danger[k, t])


def _until_first_bad(untraversable: torch.Tensor) -> torch.Tensor:
    """``[K, T]`` bool: steps up to and including the first untraversable one of each rollout."""
    bad = torch.cummax(untraversable.to(torch.uint8), dim=1).values.bool()
    prev = torch.zeros_like(bad)
    prev[:, 1:] = bad[:, :-1]
    return ~prev


@torch.no_grad()
def traversability_map(model: PhysicsModel, cfg: MapConfig | None = None, accumulator: CostMapAccumulator | None = None,
                       progress=None) -> CostMap:
    """Dense per-cell traversability cost map ``[H, W]`` of ``model.terrain`` (see module docstring).

    ``progress(done, total)``, if given, is called after each batch of start poses."""
    cfg = cfg or MapConfig()
    prims = cfg.primitives if cfg.primitives is not None else control_fan(duration=1.5, control_dt=cfg.control_dt)
    prims = prims.to(model.device, model.dtype)
    M = prims.shape[0]
    xy, yaw = start_lattice(model.grid, cfg.stride, cfg.n_headings, cfg.margin, model.dtype)
    S = xy.shape[0]
    acc = accumulator or CostMapAccumulator(model.grid, model.dtype)
    starts_per_chunk = max(1, cfg.chunk // M)
    for s0 in range(0, S, starts_per_chunk):
        sl = slice(s0, min(S, s0 + starts_per_chunk))
        n = sl.stop - sl.start
        states = model.states_at(xy[sl].repeat_interleave(M, 0), yaw[sl].repeat_interleave(M, 0))
        knots = prims.repeat(n, 1, 1)
        ro = model.rollout(states, knots, cfg.control_dt, contact_forces=cfg.use_contact_forces)
        sc = step_costs(ro.R, ro.left_map, cfg.costs, ro.force_ratio)
        settled = (ro.t > cfg.settle)[None, :].expand_as(sc.danger)
        mask = settled & _until_first_bad(sc.untraversable & settled)
        acc.add(ro.x[..., :2], sc.danger, sc.untraversable, mask & ~sc.left_map)
        _add_first_bad_footprints(acc, model, ro, sc.danger, mask & sc.untraversable & ~sc.left_map)
        if progress is not None:
            progress(sl.stop, S)
    return acc.result()


# --------------------------------------------------------------------------------------------
# kinodynamic A* over rollout segments


@dataclass
class SearchConfig:
    """Settings of :func:`plan_path` (see module docstring).

    Attributes:
        primitives: ``[M, Tk, 2]`` knots per expansion; default ``control_fan()`` (0.6 m/s arcs, 1 s, + turns in place).
        control_dt: duration of one knot, s.
        goal_tolerance: distance counting as "at the goal", m.
        bin_size: lattice bin edge for merging nodes, m.
        yaw_bins: heading bins for merging nodes.
        batch_nodes: open nodes expanded per batched simulate call.
        max_expansions: limit on expanded nodes.
        w_danger: weight of integrated danger in the edge cost (s of travel per unit danger-second).
        heuristic_weight: weighted-A* factor on ``distance / v_max`` (1 = admissible, >1 faster, less optimal).
        prune_untraversable: discard segments with any step beyond a limit (flips and leaving the map are always discarded).
        use_contact_forces: include contact-force peaks in the danger.
    """

    primitives: torch.Tensor | None = None
    control_dt: float = 0.25
    goal_tolerance: float = 0.4
    bin_size: float = 0.3
    yaw_bins: int = 16
    batch_nodes: int = 8
    max_expansions: int = 400
    w_danger: float = 4.0
    heuristic_weight: float = 1.5
    prune_untraversable: bool = True
    use_contact_forces: bool = True
    costs: CostConfig = field(default_factory=CostConfig)


@dataclass
class PathResult:
    """Best path found by :func:`plan_path`.

    Attributes:
        xy: ``[P, 2]`` m, base_link positions along the path at the simulation rate (start first).
        x: ``[P, 3]`` m, base_link positions; ``R [P, 3, 3]`` rotations.
        knots: ``[S * Tk, 2]`` the controls that drive it (v m/s, omega rad/s), one per ``control_dt``.
        cost: accumulated edge cost ``g`` of the final node (s-equivalent).
        reached: final node within ``goal_tolerance`` of the goal.
        final_distance: distance of the final node to the goal, m.
        max_roll / max_pitch: along the path, rad.
        n_expanded / n_rollouts: search effort.
        cost_map: danger of all simulated segments binned per cell (see :class:`CostMap`).
        latency: wall time, s.
        search_accumulator: the sums behind ``cost_map`` (to merge into a dense map's
            :class:`CostMapAccumulator`).
    """

    xy: torch.Tensor
    x: torch.Tensor
    R: torch.Tensor
    knots: torch.Tensor
    control_dt: float
    cost: float
    reached: bool
    final_distance: float
    max_roll: float
    max_pitch: float
    n_expanded: int
    n_rollouts: int
    cost_map: CostMap
    latency: float
    search_accumulator: CostMapAccumulator | None = None


@dataclass
class _Node:
    state: object  # physics State of one robot
    xy: tuple
    yaw: float
    g: float
    parent: int
    knots: torch.Tensor | None  # [Tk, 2] primitive that led here
    seg_x: torch.Tensor | None  # [Ts, 3]
    seg_R: torch.Tensor | None  # [Ts, 3, 3]
    seg_roll: float = 0.0
    seg_pitch: float = 0.0


@torch.no_grad()
def plan_path(model: PhysicsModel, goal, start_state=None, cfg: SearchConfig | None = None, progress=None) -> PathResult:
    """Best path from ``start_state`` (default: at rest at the map origin heading +x) to ``goal (x, y)`` m.

    A best-first (A*) search over the motion primitives: each round pops up to ``batch_nodes`` open nodes,
    simulates every primitive from each of them in one batched rollout, and keeps a child per
    (x, y, yaw) bin when it is the cheapest seen there. ``progress(expanded, max_expansions)``, if given,
    is called after each batch of expansions."""
    t0 = time.perf_counter()
    search = _Search(model, goal, start_state, cfg or SearchConfig())
    cfg = search.cfg
    while search.open_heap and search.n_expanded < cfg.max_expansions:
        if search.goal_node is not None and search.open_heap[0][0] >= search.nodes[search.goal_node].g:
            break  # no open node can beat the goal node found
        batch = search.pop_batch()
        if not batch:
            break
        search.n_expanded += len(batch)
        if progress is not None:
            progress(search.n_expanded, cfg.max_expansions)
        search.expand(batch)
    return search.result(t0)


class _Search:
    """The state of one :func:`plan_path` search: nodes, open heap, cheapest cost per bin, closed set, the
    goal node and the node closest to the goal so far, and the cost-map accumulator."""

    def __init__(self, model: PhysicsModel, goal, start_state, cfg: SearchConfig):
        self.model, self.cfg = model, cfg
        goal_t = torch.as_tensor(goal, dtype=model.dtype).reshape(-1)
        if goal_t.numel() != 2:
            raise ShapeError(f"goal must be (x, y) in m, got {list(goal_t.shape)} values")
        self.gx, self.gy = float(goal_t[0]), float(goal_t[1])
        prims = cfg.primitives if cfg.primitives is not None else control_fan(control_dt=cfg.control_dt)
        self.prims = prims.to(model.device, model.dtype)
        self.M, Tk = self.prims.shape[0], self.prims.shape[1]
        self.v_max = max(float(self.prims[..., 0].abs().max()), 1e-3)
        self.seg_time = Tk * cfg.control_dt
        if start_state is None:
            start_state = model.states_at(torch.zeros(1, 2, dtype=model.dtype), torch.zeros(1, dtype=model.dtype))
        pos, yaw = model.planar_pose(start_state)
        self.nodes = [_Node(start_state, (float(pos[0, 0]), float(pos[0, 1])), float(yaw[0]), 0.0, -1, None, None, None)]
        self.acc = CostMapAccumulator(model.grid, model.dtype)
        self.open_heap = [(self.h(self.nodes[0].xy), 0)]
        self.best_g = {self.bin_of(self.nodes[0].xy, self.nodes[0].yaw): 0.0}
        self.closed = set()
        self.goal_node, self.closest = None, 0
        if self.dist(self.nodes[0]) <= cfg.goal_tolerance:
            self.goal_node = 0
        self.n_expanded = self.n_rollouts = 0

    def h(self, xy) -> float:
        """Heuristic: the weighted time to the goal in a straight line at the fastest primitive speed."""
        return self.cfg.heuristic_weight * math.hypot(xy[0] - self.gx, xy[1] - self.gy) / self.v_max

    def bin_of(self, xy, yw) -> tuple:
        """The (x, y, yaw) bin of a pose."""
        cfg = self.cfg
        b = int(math.floor((yw % (2 * math.pi)) / (2 * math.pi) * cfg.yaw_bins)) % cfg.yaw_bins
        return (int(math.floor(xy[0] / cfg.bin_size)), int(math.floor(xy[1] / cfg.bin_size)), b)

    def dist(self, n) -> float:
        return math.hypot(n.xy[0] - self.gx, n.xy[1] - self.gy)

    def pop_batch(self) -> list:
        """Up to ``batch_nodes`` open nodes to expand (skipping closed ones and those whose bin was reached
        more cheaply later); they are closed."""
        batch = []
        while self.open_heap and len(batch) < self.cfg.batch_nodes:
            f, idx = heapq.heappop(self.open_heap)
            if idx in self.closed:
                continue
            node = self.nodes[idx]
            if node.g > self.best_g.get(self.bin_of(node.xy, node.yaw), math.inf) + 1e-9:
                continue  # a cheaper node reached this bin later
            self.closed.add(idx)
            batch.append(idx)
        return batch

    def expand(self, batch: list) -> None:
        """Simulate every primitive from every node of ``batch`` (one rollout), feed the cost map and add
        the children that survive (not flipped, not off the map, optionally not untraversable)."""
        model, cfg, M = self.model, self.cfg, self.M
        states = model.cat_states([self.nodes[i].state for i in batch], repeat=M)
        knots = self.prims.repeat(len(batch), 1, 1)
        ro = model.rollout(states, knots, cfg.control_dt, contact_forces=cfg.use_contact_forces)
        self.n_rollouts += knots.shape[0]
        sc = step_costs(ro.R, ro.left_map, cfg.costs, ro.force_ratio)
        use = ~sc.left_map & _until_first_bad(sc.untraversable)
        self.acc.add(ro.x[..., :2], sc.danger, sc.untraversable, use)
        _add_first_bad_footprints(self.acc, model, ro, sc.danger, use & sc.untraversable)
        edge = self.seg_time + cfg.w_danger * sc.danger.sum(1) * ro.dt
        bad = sc.flipped.any(1) | sc.left_map.any(1)
        if cfg.prune_untraversable:
            bad |= sc.untraversable.any(1)
        end_states = model.final_states(ro)
        end_xy, end_yaw = model.planar_pose(end_states)
        max_roll = sc.roll.abs().max(1).values
        max_pitch = sc.pitch.abs().max(1).values
        for r in range(knots.shape[0]):
            if bool(bad[r]):
                continue
            parent = batch[r // M]
            g = self.nodes[parent].g + float(edge[r])
            xy = (float(end_xy[r, 0]), float(end_xy[r, 1]))
            yw = float(end_yaw[r])
            key = self.bin_of(xy, yw)
            if g >= self.best_g.get(key, math.inf):
                continue
            self.best_g[key] = g
            self._add(_Node(model.index_state(end_states, r), xy, yw, g, parent, knots[r], ro.x[r].clone(),
                            ro.R[r].clone(), float(max_roll[r]), float(max_pitch[r])))

    def _add(self, node) -> None:
        """Open a new node; update the closest node and the goal node."""
        self.nodes.append(node)
        k = len(self.nodes) - 1
        if self.dist(node) < self.dist(self.nodes[self.closest]):
            self.closest = k
        if self.dist(node) <= self.cfg.goal_tolerance and (self.goal_node is None or node.g < self.nodes[self.goal_node].g):
            self.goal_node = k
        heapq.heappush(self.open_heap, (node.g + self.h(node.xy), k))

    def result(self, t0: float) -> PathResult:
        """The path to the goal node (else to the node closest to the goal): its poses, knots and costs;
        ``latency`` counted from ``t0`` (``time.perf_counter()``)."""
        model = self.model
        end = self.goal_node if self.goal_node is not None else self.closest
        chain, k = [], end
        while k >= 0:
            chain.append(k)
            k = self.nodes[k].parent
        chain.reverse()
        start_x, start_R = model.pose(self.nodes[0].state)
        xs, Rs, ks = [start_x[0:1]], [start_R[0:1]], []
        roll = pitch = 0.0
        for k in chain[1:]:
            xs.append(self.nodes[k].seg_x)
            Rs.append(self.nodes[k].seg_R)
            ks.append(self.nodes[k].knots)
            roll, pitch = max(roll, self.nodes[k].seg_roll), max(pitch, self.nodes[k].seg_pitch)
        x = torch.cat(xs, 0).cpu()
        R = torch.cat(Rs, 0).cpu()
        knots = torch.cat(ks, 0).cpu() if ks else torch.zeros(0, 2, dtype=model.dtype)
        fin = self.nodes[end]
        return PathResult(
            xy=x[:, :2], x=x, R=R, knots=knots, control_dt=self.cfg.control_dt, cost=fin.g,
            reached=self.dist(fin) <= self.cfg.goal_tolerance, final_distance=self.dist(fin), max_roll=roll,
            max_pitch=pitch, n_expanded=self.n_expanded, n_rollouts=self.n_rollouts, cost_map=self.acc.result(),
            latency=time.perf_counter() - t0, search_accumulator=self.acc,
        )

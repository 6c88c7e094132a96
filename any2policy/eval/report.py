"""Reports recomputed from the per-episode log only: results.csv, results.md, heatmap, bar chart.

Layouts follow the Any2Policy paper: Table 1/2 put the 12 instruction ->
observation pairings in two rows of six (Text/Audio, then Image/Video instructions), one line per
policy; Table 4 lists modality combinations against the Text -> Image baseline. Every cell is a
success rate in percent with its 95 % Wilson interval - and, where episodes share a test scene or
several training seeds are pooled, the hierarchical bootstrap interval beside it (`stats`) - and, when
control policies were evaluated, the margin over the blind and instruction-blind controls with its
bootstrap interval, because in Meta-World a policy that sees only its hand position already succeeds
on part of the episodes. Success rates, margins and scene use are over the episodes with the policy's
own instruction; the swap-control episodes (`condition == "swap"`) enter only the swap gap.
"""

from __future__ import annotations

import csv
import io
import math
from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from any2policy.common.io import atomic_path, atomic_write_text
from any2policy.eval.pairings import INSTRUCTIONS, OBSERVATIONS, Pairing, table4_pairings
from any2policy.eval.records import EpisodeRecord
from any2policy.eval.stats import (
    Interval,
    paired_difference,
    paired_episodes,
    success_interval,
    wilson_interval,
)

CONTROLS = ("blind", "instruction-blind")  # policy labels that serve as controls, not as results
FIRST_TARGETS = ("named", "another", "none")  # rollout.FirstTarget outcomes on a multi-goal scene
SWAP_FIRST_TARGETS = ("named", "asked", "another", "none")  # in a swap episode "named" is the sibling's target
SCOPES = ("all", "stock", "multi-goal")  # task groups reported separately


def own(records: Iterable[EpisodeRecord]) -> list[EpisodeRecord]:
    """The episodes run with their own task's instruction (every record of a log without the swap control)."""
    return [r for r in records if r.condition == "own"]


def scopes_of(r: EpisodeRecord) -> tuple[str, ...]:
    """The scopes an episode counts in: all, its group (stock / multi-goal), its family, its task."""
    return ("all", r.group, *((f"family:{r.family}",) if r.family else ()), f"task:{r.task}")


@dataclass(frozen=True)
class Cell:
    """Success statistics of one policy on one pairing over one scope of tasks."""

    policy: str  # policy label
    pairing: str  # Pairing.name
    scope: str  # "all" | "stock" | "multi-goal" | "family:<name>" | "task:<name>"
    n: int  # episodes
    successes: int  # episodes with success
    mean_steps: float  # mean control steps per episode
    mean_return: float  # mean episode return
    wall_s: float  # summed rollout seconds

    @property
    def rate(self) -> float:
        return self.successes / self.n if self.n else 0.0

    @property
    def ci(self) -> tuple[float, float]:
        return wilson_interval(self.successes, self.n)


def _cells(records: Iterable[EpisodeRecord]) -> dict[tuple[str, str, str], list[EpisodeRecord]]:
    """(policy, pairing, scope) -> the cell's own-instruction episodes, in log order."""
    groups: dict[tuple[str, str, str], list[EpisodeRecord]] = defaultdict(list)
    for r in own(records):
        for scope in scopes_of(r):
            groups[(r.policy, r.pairing, scope)].append(r)
    return groups


def summarise(records: Iterable[EpisodeRecord]) -> dict[tuple[str, str, str], Cell]:
    """(policy, pairing, scope) -> Cell, for the scopes all / stock / multi-goal / every family / every task,
    over the episodes with the policy's own instruction."""
    return {k: Cell(*k, n=len(rs), successes=sum(r.success for r in rs),
                    mean_steps=sum(r.steps for r in rs) / len(rs), mean_return=sum(r.ret for r in rs) / len(rs),
                    wall_s=sum(r.wall_s for r in rs))
            for k, rs in sorted(_cells(records).items())}


def cell_intervals(records: Iterable[EpisodeRecord]) -> dict[tuple[str, str, str], Interval]:
    """(policy, pairing, scope) -> the success rate's bootstrap interval over (training seed, scene)."""
    return {k: success_interval(rs) for k, rs in sorted(_cells(records).items())}


def control_units(records: Iterable[EpisodeRecord]) -> dict[tuple[str, int, str, int], EpisodeRecord]:
    """(control policy, training seed, task, seed) -> its episode: each scene a control was run on, once
    per training seed of the control.

    A blind policy ignores instruction and observation, and an instruction-blind one the instruction,
    so the same scene run on several pairings is one episode, not several: the first logged counts (pooled
    over pairings, a control's n grew with every pairing it was run on, and its interval shrank)."""
    units: dict[tuple[str, int, str, int], EpisodeRecord] = {}
    for r in own(records):
        if r.policy in CONTROLS:
            units.setdefault((r.policy, r.train_seed, r.task, r.seed), r)
    return units


def control_scenes(records: Iterable[EpisodeRecord]) -> dict[tuple[str, str, int], EpisodeRecord]:
    """(control policy, task, seed) -> its episode, once per scene whatever the pairings and training seeds
    (the first logged): for callers that pair with a control on scenes alone (the demo's closing line)."""
    scenes: dict[tuple[str, str, int], EpisodeRecord] = {}
    for (ctl, _, task, seed), r in control_units(records).items():
        scenes.setdefault((ctl, task, seed), r)
    return scenes


def control_counts(records: Iterable[EpisodeRecord]) -> dict[tuple[str, str], tuple[int, int]]:
    """(control policy, scope) -> (successes, scenes), each (training seed, task, seed) once."""
    pooled: dict[tuple[str, str], list[int]] = defaultdict(lambda: [0, 0])
    for r in control_units(records).values():
        for scope in scopes_of(r):
            pooled[(r.policy, scope)][0] += int(r.success)
            pooled[(r.policy, scope)][1] += 1
    return {k: (s, n) for k, (s, n) in pooled.items()}


def control_rates(records: Iterable[EpisodeRecord]) -> dict[tuple[str, str], float]:
    """(control policy, scope) -> success rate over the scenes it was run on, each once."""
    return {k: s / n for k, (s, n) in control_counts(records).items() if n}


@dataclass(frozen=True)
class Margin:
    """A policy's success rate minus a control's, on the (training seed, task, seed) episodes both have."""

    points: float  # mean of (policy success - control success) over the shared episodes, as a fraction
    scenes: int  # episodes of the policy's cell whose scene the control was also run on
    low: float = float("nan")  # 95 % hierarchical-bootstrap interval of `points` (stats.paired_difference)
    high: float = float("nan")


def paired_with_control(episodes: Iterable[EpisodeRecord], scenes: dict[tuple[str, str, int], EpisodeRecord],
                        control: str) -> list[tuple[bool, bool]]:
    """(episode's success, the control's on the same scene) for every episode whose scene (task, seed)
    `control` was run on (`scenes`: :func:`control_scenes`)."""
    return [(bool(r.success), bool(scenes[(control, r.task, r.seed)].success)) for r in episodes
            if (control, r.task, r.seed) in scenes]


def control_margins(records: Sequence[EpisodeRecord]) -> dict[tuple[str, str, str, str], Margin]:
    """(policy, pairing, scope, control) -> Margin, paired episode by episode.

    Subtracting the control's pooled rate compared different scenes whenever the two were run on different
    tasks or seeds (the demo runs each control on 4 seeds a task and the policy on 2: the margin mixed in
    seeds the policy never saw). Paired, a cell's margin is over exactly the episodes whose (training seed,
    task, seed) the control also has (`stats.paired_difference`: only the units both have, resampled
    together); a cell with none shared has no margin."""
    by_control: dict[str, list[EpisodeRecord]] = defaultdict(list)
    for (ctl, *_), r in control_units(records).items():
        by_control[ctl].append(r)
    out = {}
    for key, episodes in _cells(records).items():
        if key[0] in CONTROLS:
            continue
        for ctl in CONTROLS:
            d = paired_difference(episodes, by_control[ctl]) if by_control[ctl] else None
            if d is not None:
                out[(*key, ctl)] = Margin(d.estimate, d.n, d.low, d.high)
    return out


@dataclass(frozen=True)
class SwapGap:
    """The swap control of one policy on one pairing over one scope of family tasks: the same episodes
    (training seed, task, seed) run with the task's own instruction and with a sibling goal's."""

    own_successes: int  # successes with the own instruction, over the paired episodes
    swap_successes: int  # successes on the asked goal with the sibling's instruction
    gap: Interval  # mean of (own - swap) over the pairs, with its bootstrap interval; gap.n = pairs
    # which target the swap episodes reached first: "named" (the sibling's, which the instruction named),
    # "asked", "another" (the third) or "none" (SWAP_FIRST_TARGETS)
    first: dict[str, int] = field(default_factory=dict)

    @property
    def pairs(self) -> int:
        return self.gap.n


def swap_gaps(records: Sequence[EpisodeRecord]) -> dict[tuple[str, str, str], SwapGap]:
    """(policy, pairing, scope) -> SwapGap, for the scopes that hold swap episodes (all, multi-goal, each
    family, each task). A policy that follows its instruction goes to the sibling's target in the swap
    episodes and fails the asked goal: a gap near its success rate. One that ignores the instruction does
    the same in both: a gap whose interval contains 0."""
    swaps: dict[tuple[str, str, str], list[EpisodeRecord]] = defaultdict(list)
    for r in records:
        if r.condition == "swap":
            for scope in scopes_of(r):
                swaps[(r.policy, r.pairing, scope)].append(r)
    cells = _cells(records)
    out = {}
    for key, sw in sorted(swaps.items()):
        pairs = paired_episodes(cells.get(key, []), sw)
        if not pairs:
            continue
        first = Counter(b.extra.get("first_target") for _, b in pairs)
        out[key] = SwapGap(sum(a.success for a, _ in pairs), sum(b.success for _, b in pairs),
                           paired_difference(*zip(*pairs)), {o: first[o] for o in SWAP_FIRST_TARGETS})
    return out


def policies_in(records: Iterable[EpisodeRecord]) -> list[str]:
    """Policy labels in first-seen order, controls last."""
    seen: list[str] = []
    for r in records:
        if r.policy not in seen:
            seen.append(r.policy)
    return [p for p in seen if p not in CONTROLS] + [p for p in seen if p in CONTROLS]


def _diff(points: float, low: float = float("nan"), high: float = float("nan")) -> str:
    """`+23 [+5, +40]`: a difference in percentage points with its interval (none when unknown)."""
    s = f"{100 * points:+.0f}"
    return s if math.isnan(low) else f"{s} [{100 * low:+.0f}, {100 * high:+.0f}]"


def fmt_cell(c: Cell | None, margins: dict[tuple[str, str, str, str], Margin] | None = None,
             interval: Interval | None = None) -> str:
    """`57 [38-74]` (percent, 95 % Wilson), then `{41-70}` (the bootstrap over training seeds and scenes)
    where `interval` says episodes share a scene or training seeds are pooled, then
    ` (+23 [+5, +40] vs blind, +10 [-8, +27] vs ins-blind)` margins with their bootstrap intervals when known;
    a margin over fewer episodes than the cell has says so (`+23 [+5, +40] vs blind on 30/45`)."""
    if c is None or c.n == 0:
        return "-"
    lo, hi = c.ci
    s = f"{100 * c.rate:.0f} [{100 * lo:.0f}-{100 * hi:.0f}]"
    if interval is not None and interval.clustered:
        s += f" {{{100 * interval.low:.0f}-{100 * interval.high:.0f}}}"
    if margins and c.policy not in CONTROLS:
        parts = []
        for ctl, short in (("blind", "vs blind"), ("instruction-blind", "vs ins-blind")):
            m = margins.get((c.policy, c.pairing, c.scope, ctl))
            if m is not None:
                parts.append(f"{_diff(m.points, m.low, m.high)} {short}" + (f" on {m.scenes}/{c.n}" if m.scenes < c.n else ""))
        if parts:
            s += " (" + ", ".join(parts) + ")"
    return s


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def pairing_table(cells, margins, policies: Sequence[str], scope: str, title: str, intervals=None) -> str:
    """Table 1/2 layout: two blocks of six single pairings, one row per policy."""
    blocks = [[Pairing((i,), (o,)) for i in INSTRUCTIONS[:2] for o in OBSERVATIONS],
              [Pairing((i,), (o,)) for i in INSTRUCTIONS[2:] for o in OBSERVATIONS]]
    intervals = intervals or {}
    out = [f"### {title}", ""]
    for block in blocks:
        present = [p for p in block if any((pol, p.name, scope) in cells for pol in policies)]
        if not present:
            continue
        rows = [[pol] + [fmt_cell(cells.get((pol, p.name, scope)), margins, intervals.get((pol, p.name, scope)))
                         for p in present] for pol in policies]
        out += [_md_table(["Instruction -> Observation"] + [p.label for p in present], rows), ""]
    return "\n".join(out) if len(out) > 2 else ""


def combination_table(cells, margins, policies: Sequence[str], scope: str, title: str, intervals=None) -> str:
    """Table 4 layout: the Text -> Image baseline, then each combination, one column per policy."""
    combos = [Pairing.parse("text:image")] + table4_pairings()
    present = [p for p in combos if any((pol, p.name, scope) in cells for pol in policies)]
    if not any(not p.is_single for p in present):
        return ""
    intervals = intervals or {}
    rows = [["+".join(p.instructions), "+".join(p.observations)]
            + [fmt_cell(cells.get((pol, p.name, scope)), margins, intervals.get((pol, p.name, scope)))
               for pol in policies] for p in present]
    return "\n".join([f"### {title}", "", _md_table(["Instruction", "Observation", *policies], rows), ""])


def controls_table(records: Sequence[EpisodeRecord], scopes: Sequence[str]) -> str:
    counts = control_counts(records)
    rows = []
    for p in sorted({p for (p, _) in counts}):
        for scope in scopes:
            k, n = counts.get((p, scope), (0, 0))
            if n:
                lo, hi = wilson_interval(k, n)
                rows.append([p, scope, f"{k}/{n}", f"{100 * k / n:.0f} [{100 * lo:.0f}-{100 * hi:.0f}]"])
    if not rows:
        return ""
    return "\n".join(["### Controls (what a policy scores without the instruction / without seeing)", "",
                      "Each scene (task, seed) counted once per training seed, whatever pairings it was run on.", "",
                      _md_table(["Control", "Tasks", "Successes (scenes)", "Success % [95 % CI]"], rows), ""])


@dataclass(frozen=True)
class SceneUse:
    """How one policy's successes on one family and pairing spread over the family's test scenes."""

    episodes: int
    successes: int
    scenes: int  # test scenes (training seed x family x seed) evaluated
    scenes_won: int  # scenes where at least one asked goal was reached
    # which target the episode's moved point came within 5 cm of first (rollout.FirstTarget): counts of
    # "named" / "another" / "none" over the episodes whose log has it (logs before it: all zero)
    first: dict[str, int] = field(default_factory=dict)

    @property
    def beyond_one(self) -> int:
        """Successes beyond one per scene: what only the instruction explains."""
        return self.successes - self.scenes_won

    @property
    def reached(self) -> int:
        """Episodes that came within the success radius of some target (named or another)."""
        return self.first.get("named", 0) + self.first.get("another", 0)


def scene_use(records: Iterable[EpisodeRecord]) -> dict[tuple[str, str, str], SceneUse]:
    """(policy, pairing, family) -> SceneUse over the multi-goal episodes with their own instruction.

    A family's test scene is the same for every goal (one layout per seed), so a deterministic policy
    that ignores the instruction follows the same path whichever goal is asked: it reaches a second goal
    of a scene only where that path also crosses a second target (measured: the demo's instruction-blind
    control, wandering for 100 steps, did so in 2 of 4 scenes, at steps 72 and 98). Successes beyond one
    per scene above the instruction-blind control's are the instruction's doing."""
    won: dict[tuple[str, str, str], dict[tuple[int, int], int]] = defaultdict(lambda: defaultdict(int))
    eps: dict[tuple[str, str, str], int] = defaultdict(int)
    first: dict[tuple[str, str, str], Counter] = defaultdict(Counter)
    for r in own(records):
        if r.family:
            key = (r.policy, r.pairing, r.family)
            eps[key] += 1
            won[key][(r.train_seed, r.seed)] += int(r.success)
            if r.extra.get("first_target"):
                first[key][r.extra["first_target"]] += 1
    return {k: SceneUse(eps[k], sum(won[k].values()), len(won[k]), sum(v > 0 for v in won[k].values()),
                        {o: first[k][o] for o in FIRST_TARGETS})
            for k in sorted(eps)}


def scene_use_table(records: Sequence[EpisodeRecord]) -> str:
    use = scene_use(records)
    if not use:
        return ""
    rows = [[p, pairing, fam, f"{u.successes}/{u.episodes}", f"{u.scenes_won}/{u.scenes}", str(u.beyond_one),
             " / ".join(str(u.first[o]) for o in FIRST_TARGETS) if sum(u.first.values()) else "-",
             f"{u.first['named']}/{u.reached}" if u.reached else "-"]
            for (p, pairing, fam), u in use.items()]
    return "\n".join([
        "### Multi-goal scenes: goals reached per scene, and which target is reached first", "",
        ("Every goal of a family is tested on the same scenes. A policy that ignores the instruction follows the "
        "same path whichever goal is asked, so it reaches a second goal of a scene only where that path also "
        "crosses a second target (the instruction-blind control's row shows how often); successes beyond one "
        "per scene above that are the instruction's doing. The last columns say per episode which target the "
        "fingertips (reach) or the object (push) came within 5 cm of first: the named one, another, or none. "
        "Ignoring the instruction makes it the named one in about 1 of 3 episodes that reach a target; "
        "following it, in all of them, whether or not the episode then succeeds."), "",
        _md_table(["Policy", "Pairing", "Family", "Successes", "Scenes with a success", "Successes beyond one per scene",
                   "First target: named / another / none", "Named first, of those reaching one"], rows), ""])


def swap_table(gaps: dict[tuple[str, str, str], SwapGap]) -> str:
    """The swap gap per policy, pairing and family, and pooled over the families."""
    rows = []
    for (p, pairing, scope), g in gaps.items():
        if scope.startswith("family:") or scope == "multi-goal":
            n = g.pairs
            rows.append([p, pairing, scope[len("family:"):] if scope != "multi-goal" else "all families", str(n),
                         f"{g.own_successes}/{n}", f"{g.swap_successes}/{n}", _diff(g.gap.estimate, g.gap.low, g.gap.high),
                         " / ".join(str(g.first[o]) for o in SWAP_FIRST_TARGETS) if sum(g.first.values()) else "-"])
    if not rows:
        return ""
    return "\n".join([
        "### Swap control: does the policy follow its instruction?", "",
        ("Every family episode is run again on the same scene, asked the same goal, with the instruction of a "
         "sibling goal of the family (each modality drawn from the sibling's held-out assets, as for the "
         "sibling's own episode of that seed). Swap gap = success with the own instruction minus success with "
         "the sibling's, in points, paired on the same (training seed, task, seed), with its 95 % bootstrap "
         "interval over training seeds, then scenes. A policy that follows its instruction goes to the sibling's "
         "target and loses the asked goal (the scripted expert: a gap near its success rate); one that ignores "
         "it does the same in both (an interval containing 0). The last column says which target the swap "
         "episodes reached first: the one the swapped instruction named, the asked one, the third, or none."), "",
        _md_table(["Policy", "Pairing", "Family", "Pairs", "Own instruction", "Sibling's instruction",
                   "Swap gap [95 % CI]", "Swap first target: named / asked / another / none"], rows), ""])


def per_task_table(cells, policies: Sequence[str], intervals=None) -> str:
    tasks = sorted({s[5:] for (_, _, s) in cells if s.startswith("task:")})
    pairings = sorted({p for (_, p, _) in cells})
    intervals = intervals or {}
    rows = []
    for pol in policies:
        for t in tasks:
            row = [pol, t] + [fmt_cell(cells.get((pol, p, f"task:{t}")), interval=intervals.get((pol, p, f"task:{t}")))
                              for p in pairings]
            if any(x != "-" for x in row[2:]):
                rows.append(row)
    return "\n".join(["### Per task", "", _md_table(["Policy", "Task", *pairings], rows), ""])


CSV_HEADER = ("policy", "pairing", "scope", "n", "successes", "success_rate", "ci_low", "ci_high",
              "margin_vs_blind", "margin_vs_instruction_blind", "margin_scenes_vs_blind",
              "margin_scenes_vs_instruction_blind", "mean_steps", "mean_return", "wall_s",
              # bootstrap over (training seed, scene): the success rate's interval, the margins', the swap gap
              "train_seeds", "units", "boot_low", "boot_high",
              "margin_low_vs_blind", "margin_high_vs_blind",
              "margin_low_vs_instruction_blind", "margin_high_vs_instruction_blind",
              "swap_pairs", "swap_own_successes", "swap_successes", "swap_gap", "swap_gap_low", "swap_gap_high")


def cells_to_csv(cells, margins: dict[tuple[str, str, str, str], Margin],
                 intervals: dict[tuple[str, str, str], Interval] | None = None,
                 gaps: dict[tuple[str, str, str], SwapGap] | None = None) -> str:
    """One row per cell; margins are paired over the episodes shared with each control (`*_scenes`), the
    swap gap over the cell's episodes that have a swap episode (`swap_pairs`)."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(CSV_HEADER)
    f4 = lambda x: "" if math.isnan(x) else f"{x:.4f}"
    for key, c in cells.items():
        lo, hi = c.ci
        ms = [margins.get((*key, ctl)) for ctl in CONTROLS]
        iv, g = (intervals or {}).get(key), (gaps or {}).get(key)
        w.writerow([c.policy, c.pairing, c.scope, c.n, c.successes, f4(c.rate), f4(lo), f4(hi),
                    *[f4(m.points) if m else "" for m in ms], *[m.scenes if m else "" for m in ms],
                    f"{c.mean_steps:.1f}", f"{c.mean_return:.3f}", f"{c.wall_s:.1f}",
                    *([iv.seeds, iv.units, f4(iv.low), f4(iv.high)] if iv else [""] * 4),
                    *[f4(x) if m else "" for m in ms for x in ((m.low, m.high) if m else (0, 0))],
                    *([g.pairs, g.own_successes, g.swap_successes, f4(g.gap.estimate), f4(g.gap.low), f4(g.gap.high)]
                      if g else [""] * 6)])
    return buf.getvalue()


def render_markdown(records: Sequence[EpisodeRecord], title: str = "Evaluation", notes: str = "") -> str:
    cells = summarise(records)
    margins = control_margins(records)
    intervals = cell_intervals(records)
    policies = policies_in(records)
    mains = [p for p in policies if p not in CONTROLS] or policies
    scopes = [s for s in SCOPES if any(k[2] == s for k in cells)]
    n_per = sorted({c.n for (p, _, s), c in cells.items() if s == "all"})
    n_swap = sum(r.condition == "swap" for r in records)
    seeds = sorted({r.train_seed for r in records})
    parts = [f"# {title}", "",
             f"{len(records)} episodes" + (f" ({n_swap} of them the swap control)" if n_swap else "")
             + f"; episodes per policy x pairing: {', '.join(map(str, n_per))}; training seeds "
             f"{', '.join(map(str, seeds))}. Cells: success % [95 % Wilson interval]"
             + (", then {95 % bootstrap interval} where episodes share a test scene or several training seeds "
                "are pooled (Wilson then treats dependent episodes as independent): training seeds resampled, "
                "then scenes (a family's scene: all its goals at one seed)"
                if any(iv.clustered for iv in intervals.values()) else "")
             + (" (margin over the controls in points [95 % bootstrap interval], paired on the (training seed, "
                "task, seed) episodes both were run on)" if margins else "")
             + ". Recomputed from `episodes.jsonl`.", ""]
    if notes:
        parts += [notes, ""]
    for scope in scopes:
        if scope != "all" and len(scopes) <= 2:
            continue  # only one task group: `all` already is it
        label = {"all": "all tasks", "stock": "stock single-scene tasks",
                 "multi-goal": "multi-goal families (only the instruction tells the goal)"}[scope]
        parts.append(pairing_table(cells, margins, mains, scope, f"Table 1 layout - {label}", intervals))
        parts.append(combination_table(cells, margins, mains, scope, f"Table 4 layout - {label}", intervals))
    parts += [controls_table(records, scopes), swap_table(swap_gaps(records)), scene_use_table(records),
              seen_assets_table(records), per_task_table(cells, policies, intervals)]
    return "\n".join(p for p in parts if p is not None) + "\n"


def seen_assets_table(records: Sequence[EpisodeRecord]) -> str | None:
    """Episodes whose instruction was a training asset (the task had no held-out one of that modality:
    `extra["<modality>_split"] == "train"`), per policy and pairing; None when every one was held out."""
    seen: Counter = Counter()
    total: Counter = Counter()
    for r in own(records):
        total[(r.policy, r.pairing)] += 1
        mods = sorted(k.removesuffix("_split") for k, v in r.extra.items() if k.endswith("_split") and v == "train")
        if mods:
            seen[(r.policy, r.pairing, ", ".join(mods))] += 1
    if not seen:
        return None
    lines = ["## Instructions seen in training", "",
             "These cells mix held-out and training instruction assets (tasks without a held-out one).", "",
             "| policy | pairing | modalities | episodes |", "|---|---|---|---|"]
    lines += [f"| {p} | {pairing} | {mods} | {n} of {total[(p, pairing)]} |" for (p, pairing, mods), n in sorted(seen.items())]
    return "\n".join(lines) + "\n"


def plot_heatmap(cells, policy: str, scope: str, path: Path) -> bool:
    """Instruction x observation success heatmap (4 x 3) for one policy; False if no single pairing ran."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    grid = np.full((len(INSTRUCTIONS), len(OBSERVATIONS)), np.nan)
    text = [["" for _ in OBSERVATIONS] for _ in INSTRUCTIONS]
    for i, ins in enumerate(INSTRUCTIONS):
        for j, obs in enumerate(OBSERVATIONS):
            c = cells.get((policy, f"{ins}:{obs}", scope))
            if c and c.n:
                grid[i, j] = 100 * c.rate
                lo, hi = c.ci
                text[i][j] = f"{100 * c.rate:.0f}%\n[{100 * lo:.0f}-{100 * hi:.0f}]\nn={c.n}"
    if np.isnan(grid).all():
        return False
    fig, ax = plt.subplots(figsize=(5.2, 4.6))
    im = ax.imshow(grid, vmin=0, vmax=100, cmap="viridis")
    for i in range(len(INSTRUCTIONS)):
        for j in range(len(OBSERVATIONS)):
            if text[i][j]:
                ax.text(j, i, text[i][j], ha="center", va="center", fontsize=8,
                        color="white" if grid[i, j] < 60 else "black")
    ax.set_xticks(range(len(OBSERVATIONS)), [o.replace("pointcloud", "point cloud") for o in OBSERVATIONS])
    ax.set_yticks(range(len(INSTRUCTIONS)), [i.replace("_", " ") for i in INSTRUCTIONS])
    ax.set_xlabel("observation")
    ax.set_ylabel("instruction")
    ax.set_title(f"{policy}: success % ({scope})", fontsize=10)
    fig.colorbar(im, ax=ax, fraction=0.046)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    return True


def plot_combinations(cells, controls, policy: str, scope: str, path: Path) -> bool:
    """Bar chart of Table 4's combinations (with 95 % CI whiskers and control lines)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    combos = [p for p in [Pairing.parse("text:image")] + table4_pairings() if (policy, p.name, scope) in cells]
    if not any(not p.is_single for p in combos):
        return False
    rates = [100 * cells[(policy, p.name, scope)].rate for p in combos]
    cis = [cells[(policy, p.name, scope)].ci for p in combos]
    err = [[r - 100 * lo for r, (lo, _) in zip(rates, cis)], [100 * hi - r for r, (_, hi) in zip(rates, cis)]]
    fig, ax = plt.subplots(figsize=(7, 0.5 * len(combos) + 1.5))
    ax.barh(range(len(combos)), rates, xerr=err, color="tab:blue", alpha=0.8, capsize=3)
    ax.set_yticks(range(len(combos)), [p.name.replace(":", " -> ") for p in combos], fontsize=8)
    ax.invert_yaxis()
    for ctl, style in (("blind", "--"), ("instruction-blind", ":")):
        if (ctl, scope) in controls:  # the control's own rate over all its scenes (the table's margins are paired)
            ax.axvline(100 * controls[(ctl, scope)], color="tab:red", linestyle=style, label=f"{ctl} (all its scenes)")
    if any((c, scope) in controls for c in CONTROLS):
        ax.legend(fontsize=8)
    ax.set_xlim(0, 100)
    ax.set_xlabel("success % (95 % Wilson interval)")
    ax.set_title(f"{policy}: modality combinations ({scope})", fontsize=10)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=120)
    plt.close(fig)
    return True


def summary_lines(records: Sequence[EpisodeRecord]) -> list[str]:
    """One terminal line per policy x pairing: successes, rate, CI, margin over controls, and on the
    multi-goal families which target the episodes reached first (named / another / none), how often the
    named one of those that reached one, and the goals reached per scene; then, where the swap control
    ran, a line with its gap pooled over the families and per family."""
    cells = summarise(records)
    margins = control_margins(records)
    intervals = cell_intervals(records)
    gaps = swap_gaps(records)
    use: dict[tuple[str, str], list[SceneUse]] = defaultdict(list)
    for (p, pairing, _), u in scene_use(records).items():
        use[(p, pairing)].append(u)
    lines = []
    for (p, pairing, s), c in cells.items():
        if s != "all":
            continue
        tail = ""
        us = use.get((p, pairing), [])
        first = Counter()
        for u in us:
            first.update(u.first)
        if first and sum(first.values()):
            reached = first["named"] + first["another"]
            tail = (f"  families, first target named/another/none: {' / '.join(str(first[o]) for o in FIRST_TARGETS)}"
                    f" (named in {first['named']} of {reached} reaching one); scenes with a success "
                    f"{sum(u.scenes_won for u in us)}/{sum(u.scenes for u in us)}, "
                    f"{sum(u.beyond_one for u in us)} beyond one per scene")
        lines.append(f"{c.policy:<18} {c.pairing:<40} {c.successes:>3}/{c.n:<3} "
                     f"{fmt_cell(c, margins, intervals.get((p, pairing, s)))}{tail}")
        pooled = gaps.get((p, pairing, "multi-goal"))
        if pooled is not None:
            fams = [f"{scope[len('family:'):]} {_diff(g.gap.estimate, g.gap.low, g.gap.high)} on {g.pairs}"
                    for (q, pr, scope), g in gaps.items() if (q, pr) == (p, pairing) and scope.startswith("family:")]
            lines.append(f"{'':<18} {'  swap gap (own - sibling instruction)':<40} "
                         f"{_diff(pooled.gap.estimate, pooled.gap.low, pooled.gap.high)} on {pooled.pairs} pairs"
                         + (f" ({'; '.join(fams)})" if fams else ""))
    return lines


def write_report(records: Sequence[EpisodeRecord], out: Path, title: str = "Evaluation",
                 notes: str = "") -> dict[str, Path]:
    """Write results.md, results.csv and the plots into `out`; returns the paths written."""
    out = Path(out)
    cells = summarise(records)
    controls = control_rates(records)
    paths = {"md": out / "results.md", "csv": out / "results.csv"}
    atomic_write_text(paths["md"], render_markdown(records, title, notes))
    atomic_write_text(paths["csv"], cells_to_csv(cells, control_margins(records), cell_intervals(records),
                                                 swap_gaps(records)))
    for pol in [p for p in policies_in(records) if p not in CONTROLS]:
        for scope in [s for s in SCOPES if any(k[0] == pol and k[2] == s for k in cells)]:
            slug = f"{pol}_{scope}".replace("/", "-")
            if plot_heatmap(cells, pol, scope, out / f"heatmap_{slug}.png"):
                paths[f"heatmap_{slug}"] = out / f"heatmap_{slug}.png"
            if plot_combinations(cells, controls, pol, scope, out / f"combinations_{slug}.png"):
                paths[f"combinations_{slug}"] = out / f"combinations_{slug}.png"
    return paths


def cells_as_dicts(records: Sequence[EpisodeRecord]) -> list[dict]:
    """The summary as plain dicts (for tests and JSON output)."""
    return [{**asdict(c), "rate": c.rate, "ci": c.ci} for c in summarise(records).values()]

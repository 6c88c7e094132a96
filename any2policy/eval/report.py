"""Reports recomputed from the per-episode log only: results.csv, results.md, heatmap, bar chart.

Layouts follow the Any2Policy paper: Table 1/2 put the 12 instruction ->
observation pairings in two rows of six (Text/Audio, then Image/Video instructions), one line per
policy; Table 4 lists modality combinations against the Text -> Image baseline. Every cell is a
success rate in percent with its 95 % Wilson interval, and - when control policies were evaluated -
the margin over the blind and instruction-blind controls, because in Meta-World a policy that sees
only its hand position already succeeds on part of the episodes.
"""

from __future__ import annotations

import csv
import io
from collections import Counter, defaultdict
from collections.abc import Iterable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

from any2policy.common.io import atomic_path, atomic_write_text
from any2policy.eval.pairings import INSTRUCTIONS, OBSERVATIONS, Pairing, table4_pairings
from any2policy.eval.records import EpisodeRecord
from any2policy.eval.stats import wilson_interval

CONTROLS = ("blind", "instruction-blind")  # policy labels that serve as controls, not as results
FIRST_TARGETS = ("named", "another", "none")  # rollout.FirstTarget outcomes on a multi-goal scene
SCOPES = ("all", "stock", "multi-goal")  # task groups reported separately


@dataclass(frozen=True)
class Cell:
    """Success statistics of one policy on one pairing over one scope of tasks."""

    policy: str  # policy label
    pairing: str  # Pairing.name
    scope: str  # "all" | "stock" | "multi-goal" | "task:<name>"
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


def _in_scope(r: EpisodeRecord, scope: str) -> bool:
    if scope == "all":
        return True
    if scope.startswith("task:"):
        return r.task == scope[5:]
    return r.group == scope


def summarise(records: Iterable[EpisodeRecord]) -> dict[tuple[str, str, str], Cell]:
    """(policy, pairing, scope) -> Cell, for the scopes all / stock / multi-goal / every task."""
    groups: dict[tuple[str, str, str], list[EpisodeRecord]] = defaultdict(list)
    for r in records:
        for scope in (*SCOPES, f"task:{r.task}"):
            if _in_scope(r, scope):
                groups[(r.policy, r.pairing, scope)].append(r)
    return {k: Cell(*k, n=len(rs), successes=sum(r.success for r in rs),
                    mean_steps=sum(r.steps for r in rs) / len(rs), mean_return=sum(r.ret for r in rs) / len(rs),
                    wall_s=sum(r.wall_s for r in rs))
            for k, rs in sorted(groups.items())}


def control_scenes(records: Iterable[EpisodeRecord]) -> dict[tuple[str, str, int], EpisodeRecord]:
    """(control policy, task, seed) -> its episode: each scene a control was run on, once.

    A blind policy ignores instruction and observation, and an instruction-blind one the instruction,
    so the same scene run on several pairings is one episode, not several: the first logged counts (pooled
    over pairings, a control's n grew with every pairing it was run on, and its interval shrank)."""
    scenes: dict[tuple[str, str, int], EpisodeRecord] = {}
    for r in records:
        if r.policy in CONTROLS:
            scenes.setdefault((r.policy, r.task, r.seed), r)
    return scenes


def control_counts(records: Iterable[EpisodeRecord]) -> dict[tuple[str, str], tuple[int, int]]:
    """(control policy, scope) -> (successes, scenes), each scene (task, seed) once."""
    pooled: dict[tuple[str, str], list[int]] = defaultdict(lambda: [0, 0])
    for r in control_scenes(records).values():
        for scope in (*SCOPES, f"task:{r.task}"):
            if _in_scope(r, scope):
                pooled[(r.policy, scope)][0] += int(r.success)
                pooled[(r.policy, scope)][1] += 1
    return {k: (s, n) for k, (s, n) in pooled.items()}


def control_rates(records: Iterable[EpisodeRecord]) -> dict[tuple[str, str], float]:
    """(control policy, scope) -> success rate over the scenes it was run on, each once."""
    return {k: s / n for k, (s, n) in control_counts(records).items() if n}


@dataclass(frozen=True)
class Margin:
    """A policy's success rate minus a control's, on the scenes (task, seed) both were run on."""

    points: float  # mean of (policy success - control success) over the shared scenes, as a fraction
    scenes: int  # episodes of the policy's cell whose scene the control was also run on


def paired_with_control(episodes: Iterable[EpisodeRecord], scenes: dict[tuple[str, str, int], EpisodeRecord],
                        control: str) -> list[tuple[bool, bool]]:
    """(episode's success, the control's on the same scene) for every episode whose scene (task, seed)
    `control` was run on (`scenes`: :func:`control_scenes`)."""
    return [(bool(r.success), bool(scenes[(control, r.task, r.seed)].success)) for r in episodes
            if (control, r.task, r.seed) in scenes]


def control_margins(records: Sequence[EpisodeRecord]) -> dict[tuple[str, str, str, str], Margin]:
    """(policy, pairing, scope, control) -> Margin, paired scene by scene.

    Subtracting the control's pooled rate compared different scenes whenever the two were run on different
    tasks or seeds (the demo runs each control on 4 seeds a task and the policy on 2: the margin mixed in
    seeds the policy never saw). Paired, a cell's margin is over exactly the scenes it shares with the
    control; a cell with none shared has no margin."""
    scenes = control_scenes(records)
    cells: dict[tuple[str, str, str], list[EpisodeRecord]] = defaultdict(list)
    for r in records:
        if r.policy not in CONTROLS:
            for scope in (*SCOPES, f"task:{r.task}"):
                if _in_scope(r, scope):
                    cells[(r.policy, r.pairing, scope)].append(r)
    out = {}
    for key, episodes in cells.items():
        for ctl in CONTROLS:
            pairs = paired_with_control(episodes, scenes, ctl)
            if pairs:
                out[(*key, ctl)] = Margin(sum(a - b for a, b in pairs) / len(pairs), len(pairs))
    return out


def policies_in(records: Iterable[EpisodeRecord]) -> list[str]:
    """Policy labels in first-seen order, controls last."""
    seen: list[str] = []
    for r in records:
        if r.policy not in seen:
            seen.append(r.policy)
    return [p for p in seen if p not in CONTROLS] + [p for p in seen if p in CONTROLS]


def fmt_cell(c: Cell | None, margins: dict[tuple[str, str, str, str], Margin] | None = None) -> str:
    """`57 [38-74]` (percent, 95 % Wilson) and ` (+23 vs blind, +10 vs ins-blind)` margins when known; a margin
    over fewer scenes than the cell has says so (`+23 vs blind on 30/45`)."""
    if c is None or c.n == 0:
        return "-"
    lo, hi = c.ci
    s = f"{100 * c.rate:.0f} [{100 * lo:.0f}-{100 * hi:.0f}]"
    if margins and c.policy not in CONTROLS:
        parts = []
        for ctl, short in (("blind", "vs blind"), ("instruction-blind", "vs ins-blind")):
            m = margins.get((c.policy, c.pairing, c.scope, ctl))
            if m is not None:
                parts.append(f"{100 * m.points:+.0f} {short}" + (f" on {m.scenes}/{c.n}" if m.scenes < c.n else ""))
        if parts:
            s += " (" + ", ".join(parts) + ")"
    return s


def _md_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def pairing_table(cells, margins, policies: Sequence[str], scope: str, title: str) -> str:
    """Table 1/2 layout: two blocks of six single pairings, one row per policy."""
    blocks = [[Pairing((i,), (o,)) for i in INSTRUCTIONS[:2] for o in OBSERVATIONS],
              [Pairing((i,), (o,)) for i in INSTRUCTIONS[2:] for o in OBSERVATIONS]]
    out = [f"### {title}", ""]
    for block in blocks:
        present = [p for p in block if any((pol, p.name, scope) in cells for pol in policies)]
        if not present:
            continue
        rows = [[pol] + [fmt_cell(cells.get((pol, p.name, scope)), margins) for p in present]
                for pol in policies]
        out += [_md_table(["Instruction -> Observation"] + [p.label for p in present], rows), ""]
    return "\n".join(out) if len(out) > 2 else ""


def combination_table(cells, margins, policies: Sequence[str], scope: str, title: str) -> str:
    """Table 4 layout: the Text -> Image baseline, then each combination, one column per policy."""
    combos = [Pairing.parse("text:image")] + table4_pairings()
    present = [p for p in combos if any((pol, p.name, scope) in cells for pol in policies)]
    if not any(not p.is_single for p in present):
        return ""
    rows = [["+".join(p.instructions), "+".join(p.observations)]
            + [fmt_cell(cells.get((pol, p.name, scope)), margins) for pol in policies] for p in present]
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
                      "Each scene (task, seed) counted once, whatever pairings it was run on.", "",
                      _md_table(["Control", "Tasks", "Successes (scenes)", "Success % [95 % CI]"], rows), ""])


@dataclass(frozen=True)
class SceneUse:
    """How one policy's successes on one family and pairing spread over the family's test scenes."""

    episodes: int
    successes: int
    scenes: int  # test scenes (family x seed) evaluated
    scenes_won: int  # scenes where at least one asked goal was reached
    # which target the episode's moved point came within 5 cm of first (rollout.FirstTarget): counts of
    # "named" / "another" / "none" over the episodes whose log has it (logs before it: all zero)
    first: dict[str, int] = field(default_factory=dict)

    @property
    def beyond_one(self) -> int:
        """Successes beyond one per scene: what only the instruction explains."""
        return self.successes - self.scenes_won


def scene_use(records: Iterable[EpisodeRecord]) -> dict[tuple[str, str, str], SceneUse]:
    """(policy, pairing, family) -> SceneUse over the multi-goal episodes.

    A family's test scene is the same for every goal (one layout per seed), so a deterministic policy
    that ignores the instruction follows the same path whichever goal is asked: it reaches a second goal
    of a scene only where that path also crosses a second target (measured: the demo's instruction-blind
    control, wandering for 100 steps, did so in 2 of 4 scenes, at steps 72 and 98). Successes beyond one
    per scene above the instruction-blind control's are the instruction's doing."""
    won: dict[tuple[str, str, str], dict[int, int]] = defaultdict(lambda: defaultdict(int))
    eps: dict[tuple[str, str, str], int] = defaultdict(int)
    first: dict[tuple[str, str, str], Counter] = defaultdict(Counter)
    for r in records:
        if r.family:
            key = (r.policy, r.pairing, r.family)
            eps[key] += 1
            won[key][r.seed] += int(r.success)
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
             " / ".join(str(u.first[o]) for o in FIRST_TARGETS) if sum(u.first.values()) else "-"]
            for (p, pairing, fam), u in use.items()]
    return "\n".join([
        "### Multi-goal scenes: goals reached per scene, and which target is reached first", "",
        ("Every goal of a family is tested on the same scenes. A policy that ignores the instruction follows the "
        "same path whichever goal is asked, so it reaches a second goal of a scene only where that path also "
        "crosses a second target (the instruction-blind control's row shows how often); successes beyond one "
        "per scene above that are the instruction's doing. The last column says per episode which target the "
        "fingertips (reach) or the object (push) came within 5 cm of first: the named one, another, or none. "
        "Ignoring the instruction makes it the named one in about 1 of 3 episodes that reach a target; "
        "following it, in all of them, whether or not the episode then succeeds."), "",
        _md_table(["Policy", "Pairing", "Family", "Successes", "Scenes with a success", "Successes beyond one per scene",
                   "First target: named / another / none"], rows), ""])


def per_task_table(cells, policies: Sequence[str]) -> str:
    tasks = sorted({s[5:] for (_, _, s) in cells if s.startswith("task:")})
    pairings = sorted({p for (_, p, _) in cells})
    rows = []
    for pol in policies:
        for t in tasks:
            row = [pol, t] + [fmt_cell(cells.get((pol, p, f"task:{t}"))) for p in pairings]
            if any(x != "-" for x in row[2:]):
                rows.append(row)
    return "\n".join(["### Per task", "", _md_table(["Policy", "Task", *pairings], rows), ""])


def cells_to_csv(cells, margins: dict[tuple[str, str, str, str], Margin]) -> str:
    """One row per cell; margins are paired over the scenes shared with each control (`*_scenes`)."""
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["policy", "pairing", "scope", "n", "successes", "success_rate", "ci_low", "ci_high",
                "margin_vs_blind", "margin_vs_instruction_blind", "margin_scenes_vs_blind",
                "margin_scenes_vs_instruction_blind", "mean_steps", "mean_return", "wall_s"])
    for c in cells.values():
        lo, hi = c.ci
        ms = [margins.get((c.policy, c.pairing, c.scope, ctl)) for ctl in CONTROLS]
        w.writerow([c.policy, c.pairing, c.scope, c.n, c.successes, f"{c.rate:.4f}", f"{lo:.4f}", f"{hi:.4f}",
                    *[f"{m.points:.4f}" if m else "" for m in ms], *[m.scenes if m else "" for m in ms],
                    f"{c.mean_steps:.1f}", f"{c.mean_return:.3f}", f"{c.wall_s:.1f}"])
    return buf.getvalue()


def render_markdown(records: Sequence[EpisodeRecord], title: str = "Evaluation", notes: str = "") -> str:
    cells = summarise(records)
    margins = control_margins(records)
    policies = policies_in(records)
    mains = [p for p in policies if p not in CONTROLS] or policies
    scopes = [s for s in SCOPES if any(k[2] == s for k in cells)]
    n_per = sorted({c.n for (p, _, s), c in cells.items() if s == "all"})
    parts = [f"# {title}", "",
             f"{len(records)} episodes; episodes per policy x pairing: {', '.join(map(str, n_per))}. "
             "Cells: success % [95 % Wilson interval]"
             + (" (margin over the controls in points, paired on the scenes both were run on)" if margins else "")
             + ". Recomputed from `episodes.jsonl`.", ""]
    if notes:
        parts += [notes, ""]
    for scope in scopes:
        if scope != "all" and len(scopes) <= 2:
            continue  # only one task group: `all` already is it
        label = {"all": "all tasks", "stock": "stock single-scene tasks",
                 "multi-goal": "multi-goal families (only the instruction tells the goal)"}[scope]
        parts.append(pairing_table(cells, margins, mains, scope, f"Table 1 layout - {label}"))
        parts.append(combination_table(cells, margins, mains, scope, f"Table 4 layout - {label}"))
    parts += [controls_table(records, scopes), scene_use_table(records), seen_assets_table(records),
              per_task_table(cells, policies)]
    return "\n".join(p for p in parts if p is not None) + "\n"


def seen_assets_table(records: Sequence[EpisodeRecord]) -> str | None:
    """Episodes whose instruction was a training asset (the task had no held-out one of that modality:
    `extra["<modality>_split"] == "train"`), per policy and pairing; None when every one was held out."""
    seen: Counter = Counter()
    total: Counter = Counter()
    for r in records:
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
    multi-goal families which target the episodes reached first (named / another / none)."""
    cells = summarise(records)
    margins = control_margins(records)
    first: dict[tuple[str, str], Counter] = defaultdict(Counter)
    for (p, pairing, _), u in scene_use(records).items():
        first[(p, pairing)].update(u.first)
    lines = []
    for (p, pairing, s), c in cells.items():
        if s == "all":
            f = first.get((p, pairing))
            tail = f"  families, first target named/another/none: {' / '.join(str(f[o]) for o in FIRST_TARGETS)}" \
                if f and sum(f.values()) else ""
            lines.append(f"{c.policy:<18} {c.pairing:<40} {c.successes:>3}/{c.n:<3} {fmt_cell(c, margins)}{tail}")
    return lines


def write_report(records: Sequence[EpisodeRecord], out: Path, title: str = "Evaluation",
                 notes: str = "") -> dict[str, Path]:
    """Write results.md, results.csv and the plots into `out`; returns the paths written."""
    out = Path(out)
    cells = summarise(records)
    controls = control_rates(records)
    paths = {"md": out / "results.md", "csv": out / "results.csv"}
    atomic_write_text(paths["md"], render_markdown(records, title, notes))
    atomic_write_text(paths["csv"], cells_to_csv(cells, control_margins(records)))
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

"""Identifiability metrics for skill discovery (Reizinger et al., "identifiability of MISL", §5, Appx. C-D).

* **R²** of a linear probe ``s ≈ A φ(o) + b`` fitted on some rollouts and scored on held-out ones
  (``r2_phi``; ``r2_phi_pos`` probes only the planar position, all a 2-D φ can hold linearly — the
  paper matches the feature dimension to the state dimension for its R² experiments);
  state dimensions whose variance is below 1e-8 are dropped first (Appx. C.3.1: they make R²
  numerically meaningless). The same for feature differences ``φ(o_{t+k}) − φ(o_t)`` against
  ``s_{t+k} − s_t``, with ``k > 1`` where single steps are numerically tiny.
* **State coverage**: the number of unique floored planar positions visited over all evaluation
  rollouts (x, y for Ant / Quadruped, x for HalfCheetah; Appx. D.7).
* **CDR²**: the harmonic mean of relative coverage ``C / C_max`` and R² (Appx. C.3), near zero when
  *either* is — R² alone cannot tell a collapsed agent from one that explored.
* **Oracle return**: the best discounted extrinsic return over the evaluation skills (zero-shot
  transfer if an oracle picked the skill).

Arrays: ``N`` rollouts, ``T`` steps, ``S`` state width, ``d`` feature width.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from any2policy.common.io import atomic_path


def r2_score(y_true: np.ndarray, y_pred: np.ndarray) -> float:
    """Coefficient of determination averaged uniformly over output dimensions (sklearn's default).
    ``y_true, y_pred [M, S]``."""
    ss_res = ((y_true - y_pred) ** 2).sum(0)
    ss_tot = ((y_true - y_true.mean(0)) ** 2).sum(0)
    return float(np.mean(1.0 - ss_res / np.maximum(ss_tot, 1e-300)))


def linear_probe_r2(x_train: np.ndarray, y_train: np.ndarray, x_test: np.ndarray, y_test: np.ndarray,
                    min_var: float = 1e-8) -> float:
    """Fit ``y ≈ [x, 1] W`` by least squares on train, return R² on test. ``x [M, d]``, ``y [M, S]``.
    Dimensions of ``y`` with variance < ``min_var`` (on train or test) are dropped."""
    x_train, x_test = np.asarray(x_train, np.float64), np.asarray(x_test, np.float64)
    y_train, y_test = np.asarray(y_train, np.float64), np.asarray(y_test, np.float64)
    keep = (y_train.var(0) >= min_var) & (y_test.var(0) >= min_var)
    if not keep.any():
        raise ValueError("every state dimension has variance < min_var: nothing to probe")
    xa = np.concatenate([x_train, np.ones((len(x_train), 1))], axis=1)
    w, *_ = np.linalg.lstsq(xa, y_train[:, keep], rcond=None)
    pred = np.concatenate([x_test, np.ones((len(x_test), 1))], axis=1) @ w
    return r2_score(y_test[:, keep], pred)


def differences(x: np.ndarray, horizon: int = 1) -> np.ndarray:
    """``x [N, T+1, D] -> x[:, k:] − x[:, :−k]`` flattened to ``[N·(T+1−k), D]``."""
    return (x[:, horizon:] - x[:, :-horizon]).reshape(-1, x.shape[-1])


def state_coverage(states: np.ndarray, dims: tuple[int, ...]) -> int:
    """Unique floored ``states[..., dims]`` over all rollouts (Zheng et al. 2025's coverage)."""
    pts = np.floor(np.asarray(states)[..., list(dims)].reshape(-1, len(dims)))
    return len(np.unique(pts, axis=0))


def cdr2(coverage: float, max_coverage: float, r2: float) -> float:
    """Coverage-dependent R²: harmonic mean of ``C / C_max`` and R² (negative R² counts as 0)."""
    c = min(1.0, coverage / max_coverage) if max_coverage > 0 else 0.0
    r = max(0.0, r2)
    return 0.0 if c + r == 0 else 2 * c * r / (c + r)


def oracle_return(rewards: np.ndarray, gamma: float = 0.99) -> float:
    """Best discounted return over rollouts. ``rewards [N, T]``."""
    disc = gamma ** np.arange(rewards.shape[1])
    return float((np.asarray(rewards) * disc).sum(1).max())


def rollout_skills(env, policy: Callable[[np.ndarray, np.ndarray], np.ndarray], skills: np.ndarray,
                   seed0: int = 2 * 10**9) -> dict[str, np.ndarray]:
    """One episode per skill (deterministic policy, seed ``seed0 + i``). Returns ``obs [N, T+1, O]``,
    ``states [N, T+1, S]`` (the simulator's qpos ‖ qvel), ``rewards [N, T]`` (extrinsic). Episodes are
    cut to the shortest one so the arrays are rectangular (the CSF environments never terminate)."""
    obs_all, st_all, rew_all = [], [], []
    for i, z in enumerate(skills):
        o = env.reset(seed0 + i)
        obs, states, rewards, done = [o], [env.true_state()], [], False
        while not done:
            o, r, term, trunc = env.step(policy(o, z))
            obs.append(o)
            states.append(env.true_state())
            rewards.append(r)
            done = term or trunc
        obs_all.append(np.stack(obs))
        st_all.append(np.stack(states))
        rew_all.append(np.asarray(rewards, dtype=np.float64))
    t = min(len(r) for r in rew_all)
    return {"obs": np.stack([o[: t + 1] for o in obs_all]), "states": np.stack([s[: t + 1] for s in st_all]),
            "rewards": np.stack([r[:t] for r in rew_all])}


def identifiability(features: np.ndarray, states: np.ndarray, rewards: np.ndarray, coverage_dims: tuple[int, ...],
                    *, horizon: int = 1, max_coverage: float | None = None, gamma: float = 0.99) -> dict[str, float]:
    """All metrics for rollouts ``features [N, T+1, d]``, ``states [N, T+1, S]``, ``rewards [N, T]``.
    The probe is fitted on even-indexed rollouts and scored on odd-indexed (held-out) ones."""
    tr, te = slice(0, None, 2), slice(1, None, 2)
    d = features.shape[-1]
    out = {
        "r2_phi": linear_probe_r2(features[tr].reshape(-1, d), states[tr].reshape(-1, states.shape[-1]),
                                  features[te].reshape(-1, d), states[te].reshape(-1, states.shape[-1])),
        "r2_delta": linear_probe_r2(differences(features[tr], horizon), differences(states[tr], horizon),
                                    differences(features[te], horizon), differences(states[te], horizon)),
        "coverage": float(state_coverage(states, coverage_dims)) if coverage_dims else float("nan"),
        "oracle_return": oracle_return(rewards, gamma),
    }
    if coverage_dims:  # the planar position alone: what a 2-D skill space can identify linearly
        pos = list(coverage_dims)
        out["r2_phi_pos"] = linear_probe_r2(features[tr].reshape(-1, d), states[tr][..., pos].reshape(-1, len(pos)),
                                            features[te].reshape(-1, d), states[te][..., pos].reshape(-1, len(pos)))
    if max_coverage:
        out["cdr2_phi"] = cdr2(out["coverage"], max_coverage, out["r2_phi"])
        out["cdr2_delta"] = cdr2(out["coverage"], max_coverage, out["r2_delta"])
    return out


def plot_phi_trajectories(features: np.ndarray, skills: np.ndarray, path: str | Path, title: str = "") -> Path:
    """φ trajectories (first two feature dimensions) coloured by the skill's angle."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    angle = np.arctan2(skills[:, 1], skills[:, 0]) if skills.shape[1] > 1 else skills[:, 0]
    colours = plt.cm.hsv((angle + np.pi) / (2 * np.pi))
    for f, c in zip(features, colours):
        y = f[:, 1] if f.shape[1] > 1 else np.arange(len(f))
        ax.plot(f[:, 0], y, color=c, lw=1.0)
    ax.set_xlabel("φ₁")
    ax.set_ylabel("φ₂" if features.shape[-1] > 1 else "t")
    ax.set_title(title or "φ trajectories, coloured by skill", fontsize=9)
    ax.grid(alpha=0.3)
    return _save_png(fig, path)


def _save_png(fig, path: str | Path) -> Path:
    """Write a matplotlib figure as PNG atomically and close it."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    path = Path(path)
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    plt.close(fig)
    return path


def plot_identifiability_curves(rows: list[dict], path: str | Path) -> Path:
    """R² (φ and Δφ), coverage and oracle return against training step, from metric rows."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [("ident/r2_phi", "R² φ(o)"), ("ident/r2_delta", "R² Δφ"), ("ident/coverage", "coverage"),
            ("ident/oracle_return", "oracle return")]
    fig, axes = plt.subplots(1, 4, figsize=(14, 3))
    for ax, (k, label) in zip(axes, keys):
        pts = [(float(r["step"]), float(r[k])) for r in rows if r.get(k) not in (None, "")]
        if pts:
            ax.plot(*zip(*pts), marker="o", lw=1.2)
        ax.set_title(label, fontsize=9)
        ax.set_xlabel("step", fontsize=8)
        ax.grid(alpha=0.3)
    return _save_png(fig, path)

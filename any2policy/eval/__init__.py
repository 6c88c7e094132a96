"""Evaluation: roll policies out in MuJoCo per instruction x observation pairing, and report.

Modules, in the order the data flows:
  pairings.py   which modalities a pairing feeds the policy (Table 1's 12 + Table 4's combinations)
  policies.py   the policy protocol `reset(instruction)` / `act(observation)` and the known policies
  rollout.py    one episode: env observation -> policy observation (dataset code path) -> action
  harness.py    many episodes over tasks x pairings x seeds, worker processes, the per-episode JSONL
  stats.py      Wilson intervals
  report.py     results.md / results.csv / heatmap / bar chart, recomputed from the JSONL only
"""

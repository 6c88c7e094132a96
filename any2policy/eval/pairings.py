"""Instruction -> observation pairings: which modalities one evaluation feeds the policy.

Names are `instructions:observations` with `+` joining modalities, e.g. `text:image` (Table 1) or
`text+image_goal:image+pointcloud` (Table 4). `all` = Table 1's 12 pairings + Table 4's combinations.
"""

from __future__ import annotations

from dataclasses import dataclass

from any2policy.common.errors import ConfigError

INSTRUCTIONS = ("text", "audio", "image_goal", "video_demo")  # paper: text, audio, image end-goal, video demo
OBSERVATIONS = ("image", "video", "pointcloud")  # paper: image, video, point cloud

# The combinations of the paper's Table 4, in its row order (the text -> image baseline is Table 1's).
TABLE4 = (
    "text+audio:image",
    "text+audio+image_goal:image",
    "text+audio+image_goal+video_demo:image",
    "text:image+video",
    "text:image+video+pointcloud",
    "text+video_demo:image+video",
    "text+image_goal:image+pointcloud",
)

LABELS = {"text": "Text", "audio": "Audio", "image_goal": "Image", "video_demo": "Video",
          "image": "Image", "video": "Video", "pointcloud": "Point Cloud"}
LONG_LABELS = {**LABELS, "image_goal": "Image End-Goal", "video_demo": "Video Demo"}


@dataclass(frozen=True, order=True)
class Pairing:
    """One evaluation condition: the instruction modalities given at reset, the observation ones per step."""

    instructions: tuple[str, ...]  # subset of INSTRUCTIONS, canonical order
    observations: tuple[str, ...]  # subset of OBSERVATIONS, canonical order

    @property
    def name(self) -> str:
        return "+".join(self.instructions) + ":" + "+".join(self.observations)

    @property
    def is_single(self) -> bool:
        """One instruction and one observation modality: a cell of the paper's Table 1."""
        return len(self.instructions) == 1 and len(self.observations) == 1

    @property
    def label(self) -> str:
        """`Text -> Image` (Table 1's short names) or `Text+Image End-Goal -> Image+Point Cloud` (Table 4's)."""
        names = LABELS if self.is_single else LONG_LABELS
        return "+".join(names[m] for m in self.instructions) + " -> " + "+".join(names[m] for m in self.observations)

    @classmethod
    def parse(cls, text: str) -> Pairing:
        """`text:image` -> Pairing(('text',), ('image',)); order-insensitive, canonicalised."""
        if text.count(":") != 1:
            raise ConfigError(f"--pairs: {text!r} is not INSTRUCTIONS:OBSERVATIONS (e.g. text:image)")
        ins, obs = (tuple(p.strip() for p in side.split("+") if p.strip()) for side in text.split(":"))
        for side, got, allowed in (("instruction", ins, INSTRUCTIONS), ("observation", obs, OBSERVATIONS)):
            bad = [m for m in got if m not in allowed]
            if bad or not got:
                raise ConfigError(f"--pairs: {text!r}: unknown or missing {side} modality {bad or ''} "
                                  f"(choose from {', '.join(allowed)})")
        return cls(tuple(m for m in INSTRUCTIONS if m in ins), tuple(m for m in OBSERVATIONS if m in obs))


def table1_pairings() -> list[Pairing]:
    """The 12 single-modality pairings, row-major by instruction as in the paper's Table 1."""
    return [Pairing((i,), (o,)) for i in INSTRUCTIONS for o in OBSERVATIONS]


def table4_pairings() -> list[Pairing]:
    return [Pairing.parse(p) for p in TABLE4]


PAIRING_GROUPS = ("all", "table1", "table4")  # names `--pairs` takes for a set of pairings


def parse_pairings(spec: str) -> list[Pairing]:
    """`all` | `table1` | `table4` | comma-separated names (duplicates removed, order kept)."""
    out: list[Pairing] = []
    for part in (p.strip() for p in spec.split(",") if p.strip()):
        group = dict(zip(PAIRING_GROUPS, (table1_pairings() + table4_pairings(), table1_pairings(),
                                          table4_pairings()))).get(part)
        for p in group if group is not None else [Pairing.parse(part)]:
            if p not in out:
                out.append(p)
    if not out:
        raise ConfigError("--pairs: no pairing given (e.g. --pairs all or --pairs text:image,audio:pointcloud)")
    return out

"""Planners by name: the rule-based ones, and checkpoints with their suffixes.

A planner *spec* is a rule-based planner's name (``RULE_PLANNERS``) or a checkpoint path with
optional suffixes (``SPEC_SUFFIXES``): ``runs/v2/fump/last.pt+oracle+pdm``. ``make_planners``
builds a list of them with unique display names, given at construction: the variant (and its
suffixes), with as many of the checkpoint's parent folders as tell two of one name apart
(``fump@v2/fump``), and the checkpoint file where it is not ``best.pt``
(``fump@v2/fump/last``).
"""
from __future__ import annotations

from pathlib import Path

RULE_PLANNERS = ("expert", "pdm_closed", "pdm_closed_all_lanes", "idm", "constant_velocity")
"""The rule-based planners by name."""
SPEC_SUFFIXES = ("+pdm", "+oracle")
"""Checkpoint spec suffixes: ``+pdm`` picks its modes by the PDM score; ``+oracle`` gives
FUMP's refinement stage the true ego state instead of the state predictor's (STP)."""


def split_spec(spec: str) -> tuple[str, tuple[str, ...]]:
    """(checkpoint path, its suffixes in SPEC_SUFFIXES) of a planner spec."""
    flags: list[str] = []
    while True:
        hit = next((f for f in SPEC_SUFFIXES if spec.endswith(f)), None)
        if hit is None:
            return spec, tuple(reversed(flags))
        flags.append(hit)
        spec = spec.removesuffix(hit)


def is_spec(spec: str) -> bool:
    """A rule-based planner's name or a checkpoint (*.pt, with optional suffixes)."""
    return spec in RULE_PLANNERS or split_spec(spec)[0].endswith(".pt")


def variant_of(name: str) -> str:
    """The variant of a display name: ``fump@study400/fump`` is ``fump``; a rule-based
    planner's name is its own."""
    return name.split("@")[0]


def base_name(spec: str) -> str:
    """A spec's name before disambiguation: the rule-based planner's, or the checkpoint's
    variant with ``+oracle`` and ``+pdm`` as its suffixes ask (the checkpoint is read)."""
    if spec in RULE_PLANNERS:
        return spec
    from models.checkpoint import read_checkpoint

    path, flags = split_spec(spec)
    name = str(read_checkpoint(path)["model_config"].get("variant", "fump"))
    return name + "+oracle" * ("+oracle" in flags) + "+pdm" * ("+pdm" in flags)


def display_names(specs: list[str], names: list[str]) -> list[str]:
    """Unique display names of specs whose base names are ``names`` (module docstring)."""

    def where(s: str, depth: int) -> str:
        path = Path(split_spec(s)[0])
        stem = "" if path.name == "best.pt" else f"/{path.stem}"
        return f"{'/'.join(path.parts[-1 - depth:-1])}{stem}"

    out = []
    for n, s in zip(names, specs, strict=True):
        if names.count(n) == 1:
            out.append(n)
            continue
        # As few parent folders as tell this checkpoint from the others of its name.
        twins = [t for m, t in zip(names, specs, strict=True) if m == n and t != s]
        depth = 2
        while depth < len(Path(s).parts) and any(where(t, depth) == where(s, depth)
                                                 for t in twins):
            depth += 1
        out.append(f"{n}@{where(s, depth)}")
    return out


def make_planner(spec: str, use_command: bool = True, device: str = "cpu",
                 name: str | None = None):
    """A planner from its spec, called ``name`` (default: its base name); a learned one runs
    on ``device``."""
    from planners.base import ConstantVelocity
    from planners.rules import ExpertPlanner, LaneFollower, PDMClosed, PDMClosedAllLanes

    rules = {"expert": ExpertPlanner, "pdm_closed": PDMClosed,
             "pdm_closed_all_lanes": PDMClosedAllLanes, "idm": LaneFollower,
             "constant_velocity": ConstantVelocity}
    if spec in rules:
        planner = rules[spec]()
        if name is not None:
            planner.name = name  # an instance attribute, set as the planner is made
        return planner
    from planners.learned import LearnedPlanner, ScoredLearnedPlanner

    path, flags = split_spec(spec)
    if not path.endswith(".pt"):
        raise ValueError(f"planner {spec!r} is neither a rule-based planner {RULE_PLANNERS} "
                         f"nor a checkpoint (*.pt, with optional suffixes {SPEC_SUFFIXES})")
    if not Path(path).is_file():
        raise FileNotFoundError(f"checkpoint {path} not found")
    oracle, pdm = "+oracle" in flags, "+pdm" in flags
    learned = LearnedPlanner(path, use_command=use_command, device=device,
                             overrides={"stp_at_eval": False} if oracle else None,
                             name=None if pdm else name, oracle=oracle)
    if oracle and not learned.model.cfg.uttd:
        raise ValueError(f"{spec}: +oracle needs a variant with the state predictor (fump), "
                         f"not {learned.model.cfg.variant}")
    return ScoredLearnedPlanner(learned, name=name) if pdm else learned


def make_planners(specs: list[str], use_command: bool = True, device: str = "cpu") -> list:
    """The planners of ``specs``, each built with its unique display name."""
    for s in specs:
        if not is_spec(s):
            raise ValueError(f"planner {s!r} is neither a rule-based planner {RULE_PLANNERS} "
                             f"nor a checkpoint (*.pt, with optional suffixes {SPEC_SUFFIXES})")
        if s not in RULE_PLANNERS and not Path(split_spec(s)[0]).is_file():
            raise FileNotFoundError(f"checkpoint {split_spec(s)[0]} not found")
    names = display_names(list(specs), [base_name(s) for s in specs])
    return [make_planner(s, use_command, device, n) for s, n in zip(specs, names, strict=True)]

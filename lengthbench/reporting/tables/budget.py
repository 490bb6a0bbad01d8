"""Training setups in tables: which preset and budget protocol a run trained under, and its updates.

A ``TrainingSetup`` is what must be equal for two runs to share a ranking: the preset (its name and
any setting that shapes training and differs from the named preset) and the budget protocol
(``updates``: update-matched; ``paper``: the papers' schedules; ``""``: a record written before
budgets were recorded). The table kinds never put runs of two setups in one section
(``tables.rows.rows_by`` keys rows by setup; ``finish_table`` checks), and ``budget_notes`` writes
one footnote per setup: the protocol, U and each row's counted updates per model
(``record.training``), e.g. ``DeMo_TaPD 310 (oaf: oaf_pretrain 155 + oaf_finetune 155) + tbm 310``.
A run that trains nothing (cv) has no setup and joins every section.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Final, Iterable, Mapping, Optional, Sequence

from lengthbench.core.presets import PRESETS, get_preset
from lengthbench.core.progress import duration_words
from lengthbench.engine.records import RunRecord

__all__ = ["TrainingSetup", "record_setup", "updates_text", "cost_text", "target_updates_text", "budget_note",
           "setup_section"]

# Preset settings that change no trained weight (how often to checkpoint, evaluation batch, the val curve).
NOT_SHAPING: Final = frozenset({"name", "eval_batch_size", "checkpoint_every_steps", "val_curve"})
_PROTOCOL_TEXT: Final = {
    "updates": "budget updates (update-matched: every deployed forecaster gets the same U optimiser updates, "
               "multi-stage methods split it across the stages that update it, auxiliary models get their own U)",
    "paper": "budget paper (the papers' schedules: every stage its full epochs, LaKD M updates per batch)",
    "": "budget not recorded (records written before budgets were; each stage trained its full epochs)",
}
_ORDER: Final = {"updates": 0, "paper": 1, "": 2}


@dataclass(frozen=True, order=True)
class TrainingSetup:
    """A run's preset and budget protocol (see the module docstring).

    Attributes:
        budget: ``updates``, ``paper`` or ``""`` (not recorded).
        preset: the preset's name.
        overrides: the settings that shape training and differ from the named preset (``epochs=10``).
    """

    budget: str
    preset: str
    overrides: str = ""

    @property
    def sort_key(self) -> tuple:
        return (_ORDER.get(self.budget, 3), self.preset, self.overrides)

    @property
    def preset_label(self) -> str:
        """``preset quick`` (``, epochs=10`` for overridden settings)."""
        return ", ".join(p for p in (f"preset {self.preset}", self.overrides) if p)

    @property
    def label(self) -> str:
        """``preset quick, budget updates`` (``, epochs=10`` for overridden settings)."""
        return f"{self.preset_label}, budget {self.budget or 'not recorded'}"


def record_setup(record: RunRecord) -> Optional[TrainingSetup]:
    """The record's setup; None for a run that trains nothing (its config holds no preset)."""
    name = record.preset_name
    if name is None:
        return None
    preset = record.config["preset"]
    named = get_preset(name, record.dataset).to_dict() if name in PRESETS else {}
    differing = [f"{key}={preset[key]}" for key in sorted(preset)
                 if key not in NOT_SHAPING and key != "budget" and key in named and preset[key] != named[key]]
    budget = str(record.training.get("protocol") or preset.get("budget") or "")
    return TrainingSetup(budget=budget, preset=name, overrides=", ".join(differing))


def _model_text(name: str, model: Mapping[str, Any], named: bool) -> str:
    """``310`` for a one-stage model, ``310 (oaf: oaf_pretrain 155 + oaf_finetune 155)`` for several,
    ``(3 per batch)`` where a stage takes several updates per batch; ``named``: prefixed by its name
    (auxiliary models, and deployed ones when there are several)."""
    stages = model.get("stages") or []
    text = str(model.get("updates", "?"))
    if len(stages) > 1:
        text += f" ({name}: " + " + ".join(f"{s.get('stage')} {s.get('updates')}" for s in stages) + ")"
    per_batch = sorted({int(s.get("updates_per_batch", 1)) for s in stages} - {1})
    if per_batch:
        text += f" ({'/'.join(map(str, per_batch))} per batch)"
    return f"{name} {text}" if named and len(stages) <= 1 else text


def updates_text(record: RunRecord) -> str:
    """A record's counted updates per model: deployed forecasters first, then ``+`` auxiliary ones;
    several deployed models of equal counts (IT) as ``5 × 310 (len10, …)``."""
    models = (record.training or {}).get("models")
    if not models:
        return "not recorded"
    deployed = {n: m for n, m in models.items() if m.get("deployed", True)}
    auxiliary = {n: m for n, m in models.items() if not m.get("deployed", True)}
    counts = {m.get("updates") for m in deployed.values()}
    if len(deployed) > 1 and len(counts) == 1 and all(len(m.get("stages") or []) <= 1 for m in deployed.values()):
        parts = [f"{len(deployed)} × {counts.pop()} ({', '.join(deployed)})"]
    else:
        parts = [_model_text(n, m, named=len(deployed) > 1) for n, m in deployed.items()]
    parts += [_model_text(n, m, named=True) for n, m in auxiliary.items()]
    text = " + ".join(parts)
    if (record.notes or {}).get("student_init") == "from the teacher" and auxiliary:
        text += " (the student starts from the teacher's weights, so it deploys the teacher's updates too)"
    adopted = [n for n, m in models.items() if any(s.get("adopted_from") for s in m.get("stages") or [])]
    if adopted:  # IT's full-length model, DTO's teacher: Ori's model, counted where it was trained
        text += f" ({', '.join(adopted)} taken from an Ori record, its updates counted there too)"
    return text


def _count_text(count: float) -> str:
    """``2.05 M`` / ``4,960``."""
    return f"{count / 1e6:.2f} M" if count >= 1e5 else f"{count:,.0f}"


def cost_text(records: Sequence[RunRecord]) -> str:
    """Training samples and training time of one row's runs (one dataset), per seed: each run's sum
    over its models (deployed and auxiliary: what the row cost to train; a model taken from an Ori
    record, IT's full-length model or DTO's teacher, counts with that run's samples and time, which
    Ori's row counts too), mean over the runs:
    ``2.05 M samples, 2.7 h (mean of 3 seeds)``. The time is wall-clock seconds on whatever machines
    trained each run (``record.training["models"][m]["seconds"]``, summed over resumed processes),
    so it compares rows only where they ran on like machines. Empty when no run recorded it."""
    samples, seconds = [], []
    for record in records:
        models = ((record.training or {}).get("models") or {}).values()
        if models and all("samples" in m for m in models):
            samples.append(sum(float(m["samples"]) for m in models))
        if models and all("seconds" in m for m in models):
            seconds.append(sum(float(m["seconds"]) for m in models))
    parts = []
    if samples:
        parts.append(f"{_count_text(sum(samples) / len(samples))} samples")
    if seconds:
        parts.append(duration_words(sum(seconds) / len(seconds)))
    if not parts:
        return ""
    n = max(len(samples), len(seconds))
    return ", ".join(parts) + (f" (mean of {n} seeds)" if n > 1 else "")


def target_updates_text(records: Iterable[RunRecord]) -> str:
    """``sim-av2 U=310`` per dataset (``U=310/312`` where seeds differ)."""
    by_dataset: dict[str, list[int]] = {}
    for record in records:
        target = (record.training or {}).get("target_updates")
        if target is not None and target not in by_dataset.setdefault(record.dataset, []):
            by_dataset[record.dataset].append(int(target))
    return "; ".join(f"{d} U={'/'.join(map(str, sorted(u)))}" for d, u in by_dataset.items() if u)


def budget_note(setup: TrainingSetup, rows: Sequence[tuple[str, Sequence[str], str]],
                records: Sequence[RunRecord]) -> str:
    """One footnote for a setup: its protocol and U (from ``records``, the setup's runs), then each
    row's counted updates per model (``rows``: row name, its runs' ``updates_text`` — every dataset
    and seed; differing counts joined by `` / `` — and its ``cost_text``), then each row's samples
    and training time per seed."""
    targets = target_updates_text(records)
    head = f"training: {setup.preset_label}; {_PROTOCOL_TEXT.get(setup.budget, 'budget ' + setup.budget)}"
    if targets and setup.budget == "updates":
        head += f"; {targets}"
    texts = [f"{name} {' / '.join(dict.fromkeys(counted))}" for name, counted, _ in rows if counted]
    costs = [f"{name} {cost}" for name, _, cost in rows if cost]
    return (head + (". Updates counted per row: " + "; ".join(texts) if texts else "")
            + (". Training samples and time per seed, all models of a row (wall clock of the machines that "
               "trained it): " + "; ".join(costs) if costs else ""))


def setup_section(base: str, setup: Optional[TrainingSetup], several: bool) -> str:
    """A row's section: ``base`` alone when the table holds one setup, else the setup's label after it."""
    if not several or setup is None:
        return base
    return f"{base}, {setup.label}" if base else setup.label

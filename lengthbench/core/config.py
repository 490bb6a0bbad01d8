"""``RunConfig``: one run's choices, typed and validated once, from the CLI or from a record.

The command line gives strings; ``RunConfig.parse`` turns them into typed values exactly once —
names checked against the registry, observation lengths parsed and checked against the dataset's
protocol (and its shortest leak-free length), ``--set`` pairs coerced strictly against the
method's and the preset's defaults. Everything after that (the runner, the method, the record)
works with typed values; ``RunConfig.from_record`` rebuilds the config of a recorded run from the
record's typed config, with no round trip through strings.

What enters a run's *hash* is assembled by the engine (``engine.runner.build_method``): the
method, its resolved options, the resolved preset, the models' full configs, the training
lengths, windows and the data's identity. Paths, device, workers, resume and the evaluated
lengths are not part of it (they do not change what is trained).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from enum import Enum, unique
from typing import TYPE_CHECKING, Any, Mapping, Optional, Sequence

from lengthbench.core.errors import UserError
from lengthbench.core.options import coerce, parse_set_options, split_preset_options

if TYPE_CHECKING:  # the protocol module needs torch; `lengthbench list` and --help must not
    from lengthbench.core.protocol import TruncationProtocol

__all__ = ["WindowMode", "RunConfig"]


@unique
class WindowMode(str, Enum):
    """Which history windows of a scene are training samples.

    ``END``: the standard one, ending at the dataset's current time (t_obs). ``ALL_ENDS``: also
    windows ending earlier, at each protocol length (what TaPD's public code trains on). A window
    ending at e < t_obs holds t_obs steps whose steps before the recording began are unobserved,
    so every method that trains several lengths of a window (TaPD, FLN, CLLS, LaKD, DTO's student)
    sees its lengths above e as the same input under different length labels (the public TaPD
    code builds only τ ≤ e); the benchmark trains on ``END``.
    """

    END = "end"
    ALL_ENDS = "all-ends"

    @classmethod
    def parse(cls, value: "str | WindowMode") -> "WindowMode":
        try:
            return cls(value)
        except ValueError:
            raise UserError(f"--windows {value!r}: choose one of {', '.join(m.value for m in cls)}") from None


def _lengths(text: Optional[str], protocol: TruncationProtocol, flag: str, min_obs_len: int) -> Optional[tuple[int,
                                                                                                               ...]]:
    """``"10,20"`` / ``"1-50"`` → validated lengths, or None when not given."""
    from lengthbench.core.protocol import parse_lengths

    if text is None:
        return None
    try:
        lengths = parse_lengths(text, protocol)
    except ValueError as error:
        raise UserError(str(error).replace("--lengths", flag)) from None
    if lengths[0] < min_obs_len:
        raise UserError(f"{flag}: length {lengths[0]} is too short for this dataset: its velocities and headings are "
                        f"derived from positions, which needs {min_obs_len} visible steps; "
                        f"give lengths >= {min_obs_len}")
    return lengths


@dataclass(frozen=True)
class RunConfig:
    """One run's choices, typed.

    Attributes:
        method, dataset, backbone: registered names.
        seed: the run's seed (model initialisation, data order, dropout).
        preset: preset name (None: the dataset kind's default).
        preset_overrides: preset settings that differ from the named preset, typed.
        options: method options given by the user, typed against the method's defaults.
        lengths: observation lengths to evaluate (None: the protocol's).
        train_lengths: observation lengths to train on (None: the protocol's).
        windows: training windows.
        data_root, cache_dir, runs_dir: where real data, the feature cache and records live.
        device, workers: how to run (not part of the run's identity).
        resume: a run folder without a complete record continues from its checkpoints, finished
            stages kept (the default; ``--resume``); False (``--restart``): its checkpoints and logs
            are deleted and it trains from scratch. Not part of the run's identity.
    """

    method: str
    dataset: str
    seed: int = 0
    preset: Optional[str] = None
    preset_overrides: Mapping[str, Any] = field(default_factory=dict)
    options: Mapping[str, Any] = field(default_factory=dict)
    backbone: str = "demo"
    lengths: Optional[tuple[int, ...]] = None
    train_lengths: Optional[tuple[int, ...]] = None
    windows: WindowMode = WindowMode.END
    data_root: Optional[str] = None
    cache_dir: Optional[str] = None
    runs_dir: Optional[str] = None
    device: Optional[str] = None
    workers: Optional[int] = None
    resume: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, "windows", WindowMode.parse(self.windows))
        object.__setattr__(self, "preset_overrides", dict(self.preset_overrides))
        object.__setattr__(self, "options", dict(self.options))
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise UserError(f"--seed {self.seed!r}: give a whole number >= 0")
        if self.workers is not None and (isinstance(self.workers, bool) or not isinstance(self.workers, int)
                                         or self.workers < 1):
            raise UserError(f"--workers {self.workers!r}: give a positive whole number")

    # ------------------------------------------------------------------ from strings (the CLI)
    @classmethod
    def parse(cls, method: str, dataset: str, *, lengths: Optional[str] = None, train_lengths: Optional[str] = None,
              set_options: Sequence[str] = (), windows: "str | WindowMode" = WindowMode.END,
              **rest: Any) -> "RunConfig":
        """The config of CLI-style arguments: names checked, lengths parsed, ``--set`` coerced.

        ``rest`` holds the typed fields as they are (seed, preset, backbone, paths, device, …).
        """
        from lengthbench.core.presets import default_preset_name, get_preset
        from lengthbench.core.registry import BACKBONES, DATASETS, METHODS

        method_cls = METHODS.get(method)
        spec = DATASETS.get(dataset)
        BACKBONES.get(rest.get("backbone", "demo"))
        preset_text, option_text = split_preset_options(parse_set_options(list(set_options)))
        base = get_preset(rest.get("preset") or default_preset_name(spec.kind), dataset)
        overridden = base.with_overrides(preset_text)  # together: settings are checked against each other
        preset_values = {k: getattr(overridden, k) for k in preset_text}
        options = {}
        for key, value in option_text.items():
            defaults = method_cls.default_options
            if key not in defaults:
                known = ", ".join(sorted(defaults)) or "none"
                raise UserError(f"--set {key}: method {method!r} has no option {key!r}; its options: {known}")
            options[key] = coerce(value, defaults[key], f"--set {key}")
        protocol, minimum = spec.protocol, spec.min_obs_len
        return cls(method=method, dataset=dataset, preset_overrides=preset_values, options=options,
                   lengths=_lengths(lengths, protocol, "--lengths", minimum),
                   train_lengths=_lengths(train_lengths, protocol, "--train-lengths", minimum),
                   windows=WindowMode.parse(windows), **rest)

    # ------------------------------------------------------------------ from a record
    @classmethod
    def from_record(cls, record: Any, data_root: Optional[str] = None, cache_dir: Optional[str] = None) -> "RunConfig":
        """The config that rebuilds a recorded run (its typed config; paths as given here)."""
        config = record.config
        preset = dict(config.get("preset", {}))
        train_lengths = config.get("train_lengths")
        return cls(method=record.method, dataset=record.dataset, seed=record.seed, preset=preset.pop("name", None),
                   preset_overrides=preset, options=dict(config.get("options", {})),
                   backbone=config.get("backbone", "demo"),
                   train_lengths=tuple(train_lengths) if train_lengths is not None else None,
                   windows=config.get("windows", WindowMode.END.value), data_root=data_root, cache_dir=cache_dir)

    def resolved_preset(self):
        """The ``Preset`` this run trains with: the named one (or the dataset kind's default) with
        ``preset_overrides`` applied."""
        from lengthbench.core.presets import default_preset_name, get_preset
        from lengthbench.core.registry import DATASETS

        name = self.preset or default_preset_name(DATASETS.get(self.dataset).kind)
        return get_preset(name, self.dataset).with_overrides(self.preset_overrides)

    def replace(self, **changes: Any) -> "RunConfig":
        return dataclasses.replace(self, **changes)

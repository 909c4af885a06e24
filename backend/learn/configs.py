"""One config dataclass per algorithm: the object shared by the CLI, the REST body and the DB.

Every field carries a one-line docstring right under it (CleanRL style) and, where it has one,
its range or its choices in the type (`Annotated[float, Range(0, 1)]`). From that one source
come the validation in `__post_init__` (ValueError naming the field and value), `to_dict` /
`from_dict` (unknown keys rejected by name), `--set key=value` parsing and `json_schema()`,
from which the REST API and the dashboard form are generated. Defaults: DESIGN.md, the thesis's
appendix A and the DAPG paper / mjrl. Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

import ast
import dataclasses
import inspect
import itertools
import json
import math
import textwrap
import types
import typing
from dataclasses import dataclass
from functools import cache
from typing import Annotated, Any, ClassVar, Union

from backend.learn.maths import DEMO_WEIGHT_FORMS


@dataclass(frozen=True)
class Range:
    """Inclusive bounds of a numeric field (None: unbounded on that side)."""

    min: float | None = None
    max: float | None = None


@dataclass(frozen=True)
class Choice:
    """The allowed values of a string field."""

    options: tuple[str, ...]

    def __init__(self, *options: str) -> None:
        object.__setattr__(self, "options", tuple(options))


class ConfigError(ValueError):
    """A config value or key that is not acceptable; the message names the field."""


# ============================================================================ base
@dataclass(frozen=True)
class _Config:
    """Fields every algorithm has."""

    ALGO: ClassVar[str] = ""

    seed: Annotated[int, Range(0, 2**31 - 1)] = 0
    """Seed of network initialisation, minibatch order and the sampler's episode streams."""
    policy_hidden: Annotated[tuple[int, ...], Range(1, 4096)] = (32, 32)
    """Hidden layer sizes of the Gaussian MLP policy (tanh)."""
    init_log_std: Annotated[float, Range(-10.0, 5.0)] = 0.0
    """Initial log standard deviation of the policy's action noise."""
    min_log_std: Annotated[float, Range(-20.0, 5.0)] = -3.0
    """Floor of the policy's log standard deviation, applied after every update."""
    eval_episodes: Annotated[int, Range(0, 10_000)] = 25
    """Episodes of the deterministic (mean-action) evaluation per iteration; 0: report the training samples' success."""
    eval_seed: Annotated[int, Range(0, 2**31 - 1)] = 1_000_000
    """Seed of the fixed initial states of the per-iteration evaluation."""
    checkpoint_every: Annotated[int, Range(1, 100_000)] = 5
    """Call the checkpoint callback every this many iterations (and after the last)."""

    def __post_init__(self) -> None:
        for name, spec in _field_specs(type(self)).items():
            object.__setattr__(self, name, spec.check(type(self).__name__, getattr(self, name)))
        self._check_relations()

    def _check_relations(self) -> None:
        """Cross-field checks (overridden where fields depend on each other)."""
        if self.min_log_std > self.init_log_std:
            raise ConfigError(f"{type(self).__name__}.min_log_std ({self.min_log_std}) must not "
                              f"exceed init_log_std ({self.init_log_std})")

    # ------------------------------------------------------------ (de)serialisation
    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-compatible dict of every field (tuples become lists)."""
        return {f.name: list(v) if isinstance(v := getattr(self, f.name), tuple) else v
                for f in dataclasses.fields(self)}

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> _Config:
        """Build from a dict of field values; unknown keys raise ConfigError naming them,
        missing keys take their defaults."""
        if not isinstance(values, dict):
            raise ConfigError(f"{cls.__name__}: expected a dict of settings, got {type(values).__name__}")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"unknown {cls.__name__} setting(s): {', '.join(map(repr, unknown))}; "
                              f"known: {', '.join(sorted(known))}")
        return cls(**values)

    def replace(self, **changes: Any) -> _Config:
        """A copy with some fields changed (validated; unknown names rejected)."""
        return type(self).from_dict({**self.to_dict(), **changes})

    @classmethod
    def parse_overrides(cls, assignments: list[str]) -> dict[str, Any]:
        """`["key=value", ...]` (CLI `--set`) → typed field values; bad keys/values raise."""
        specs = _field_specs(cls)
        out: dict[str, Any] = {}
        for item in assignments:
            key, sep, raw = item.partition("=")
            key = key.strip()
            if not sep:
                raise ConfigError(f"--set expects key=value, got {item!r}")
            if key not in specs:
                raise ConfigError(f"unknown {cls.__name__} setting {key!r}; "
                                  f"known: {', '.join(sorted(specs))}")
            out[key] = specs[key].parse(cls.__name__, raw.strip())
        return out

    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        """JSON schema of the config: per field its type, default, description, min/max or
        enum. `x-algo` names the algorithm."""
        props = {name: spec.schema() for name, spec in _field_specs(cls).items()}
        return {"title": cls.__name__, "description": (cls.__doc__ or "").strip().splitlines()[0],
                "type": "object", "x-algo": cls.ALGO, "properties": props,
                "additionalProperties": False}

    @classmethod
    def field_docs(cls) -> dict[str, str]:
        """Each field's one-line docstring."""
        return {name: spec.doc for name, spec in _field_specs(cls).items()}


# ============================================================================ algorithms
@dataclass(frozen=True)
class BCConfig(_Config):
    """Behaviour cloning: supervised regression of the demonstrated actions."""

    ALGO: ClassVar[str] = "bc"

    epochs: Annotated[int, Range(1, 10_000)] = 5
    """Passes over the demonstrations (thesis: 5); one epoch is one reported iteration."""
    lr: Annotated[float, Range(1e-7, 1.0)] = 1e-3
    """Adam learning rate (thesis: 1e-3)."""
    batch_size: Annotated[int, Range(1, 1_000_000)] = 32
    """Minibatch size in (state, action) pairs (mjrl: 32)."""
    loss: Annotated[str, Choice("mse", "nll")] = "mse"
    """`mse` on the mean action (mjrl) or `nll`, the Gaussian negative log-likelihood (also fits log-std)."""
    log_std_from_data: bool = True
    """With `mse`: set log σ = log(std of the demonstrated actions) after training (mjrl's set_variance_with_data)."""


@dataclass(frozen=True)
class NPGConfig(_Config):
    """Natural policy gradient on the task's reward (Kakade 2002; Rajeswaran et al. 2017)."""

    ALGO: ClassVar[str] = "npg"

    iterations: Annotated[int, Range(1, 100_000)] = 100
    """Policy updates (each from a fresh batch of trajectories)."""
    trajectories: Annotated[int, Range(1, 100_000)] = 200
    """Trajectories sampled per iteration (thesis: 200)."""
    step_size: Annotated[float, Range(1e-6, 10.0)] = 0.1
    """Normalised NPG step δ: α = sqrt(δ / gᵀF⁻¹g), a quadratic KL estimate of δ/2 per step; δ is mjrl's `normalized_step_size` as its NPG/DAPG use it (thesis: 0.1)."""
    cg_iters: Annotated[int, Range(1, 1000)] = 10
    """Conjugate-gradient iterations for F⁻¹g."""
    damping: Annotated[float, Range(0.0, 10.0)] = 1e-4
    """Damping added to the Fisher matrix: (F + damping·I) x = g."""
    gamma: Annotated[float, Range(0.0, 1.0)] = 0.995
    """Discount factor."""
    gae_lambda: Annotated[float, Range(0.0, 1.0)] = 0.97
    """GAE λ."""
    vf_hidden: Annotated[tuple[int, ...], Range(1, 4096)] = (128, 128)
    """Hidden layer sizes of the value MLP (ReLU; mjrl's MLP baseline)."""
    vf_epochs: Annotated[int, Range(0, 1000)] = 2
    """Value-function epochs per iteration (thesis: 2)."""
    vf_batch_size: Annotated[int, Range(1, 1_000_000)] = 64
    """Value-function minibatch size (thesis: 64)."""
    vf_lr: Annotated[float, Range(1e-7, 1.0)] = 1e-3
    """Value-function Adam learning rate (thesis: 1e-3)."""
    vf_weight_decay: Annotated[float, Range(0.0, 1.0)] = 1e-3
    """Value-function Adam weight decay (L2): mjrl's MLPBaseline reg_coef=1e-3 in the DAPG job script and the thesis code."""


@dataclass(frozen=True)
class DAPGConfig(NPGConfig):
    """Demo-augmented policy gradient: BC pre-training, then NPG with a decaying demo term."""

    ALGO: ClassVar[str] = "dapg"

    step_size: Annotated[float, Range(1e-6, 10.0)] = 0.05
    """Normalised NPG step δ: α = sqrt(δ / gᵀF⁻¹g). DAPG's released config (hand_dapg dapg.txt rl_step_size 0.05; mjrl's DAPG takes 2·kl_dist = normalized_step_size as δ), half the thesis's 0.1 (on the door human demos, seed 0, δ 0.1 settled on hovering at the handle with the latch shut; δ 0.05 learned to open the door)."""

    bc_epochs: Annotated[int, Range(0, 10_000)] = 5
    """Behaviour-cloning epochs before the first policy-gradient step (0: none)."""
    bc_lr: Annotated[float, Range(1e-7, 1.0)] = 1e-3
    """Behaviour-cloning Adam learning rate."""
    bc_batch_size: Annotated[int, Range(1, 1_000_000)] = 32
    """Behaviour-cloning minibatch size."""
    bc_transforms: bool = True
    """Normalise policy inputs/outputs with the demos' mean/std and set log σ = log(std of the demo actions) before BC, as the released DAPG job script does (BC(set_transforms=False) then compute/set_transformations and set_variance_with_data explicitly); off: raw inputs, log σ stays at init_log_std."""
    lambda0: Annotated[float, Range(0.0, 1e6)] = 0.01
    """λ0 of the demo weight w = λ0·λ1^k (released DAPG config and thesis code: 1e-2 with the `constant` form; the paper's `max_advantage` form is quoted with 0.1); 0 turns the demo term off."""
    lambda1: Annotated[float, Range(0.0, 1.0)] = 0.95
    """λ1, the per-iteration decay of the demo weight (DAPG paper and released config: 0.95; thesis code 0.99). 1 keeps the weight at λ0, as an earlier mjrl DAPG ran (its iteration counter never advanced); on the door human demos that was not faster: seed 2 rose sooner, seeds 1 and 5 later, seed 0 alike over 30 iterations."""
    demo_weight_form: Annotated[str, Choice(*DEMO_WEIGHT_FORMS)] = "constant"
    """`constant`: w = λ0·λ1^k against unit-std advantages (mjrl's DAPG: all_adv = 1e-2·[A/std(A), w]; the released code the door policy came from); `max_advantage`: w = λ0·λ1^k·max A (paper eq. 6; with λ0 0.1 its demo term is 40-200× stronger, shrinks log σ and keeps the policy on the slow BC solution)."""


_REWARD_SOURCES = ("g", "f", "logit")


@dataclass(frozen=True)
class AIRLConfig(DAPGConfig):
    """Adversarial IRL (state-only reward g and shaping h), generator DAPG on the learned reward,
    with the thesis's extensions as switches."""

    ALGO: ClassVar[str] = "airl"

    step_size: Annotated[float, Range(1e-6, 10.0)] = 0.1
    """Normalised NPG step δ of the generator: α = sqrt(δ / gᵀF⁻¹g) (thesis A.2 and its code: 0.1)."""

    disc_hidden: Annotated[tuple[int, ...], Range(1, 4096)] = (64, 64)
    """Hidden layer sizes of g(s) and h(s) (ReLU; thesis: 2×64)."""
    disc_lr: Annotated[float, Range(1e-7, 1.0)] = 1e-3
    """Discriminator Adam learning rate (thesis: 1e-3)."""
    disc_batch_size: Annotated[int, Range(2, 1_000_000)] = 256
    """Expert and policy transitions per discriminator step, each (thesis: 256)."""
    disc_steps: Annotated[int, Range(1, 100_000)] = 10
    """Discriminator gradient steps per discriminator update (AIRL code: 10)."""
    disc_min_loss: Annotated[float, Range(0.0, 10.0)] = 0.01
    """Skip a discriminator update while its loss on the new batch is below this (thesis: 0.01)."""
    disc_warmup_steps: Annotated[int, Range(0, 1_000_000)] = 300
    """Extra discriminator steps in the first iteration's update (not in the thesis; 0 reproduces it). After BC the generator gives the demo actions a far higher log π than its own samples (+25 against +11 nats on relocate), so f must first grow by that much; at disc_steps per iteration that takes ~15 iterations, in which the normalised generator steps follow a reward that is still noise and walk the policy off its BC start. Measured before disc_input_norm existed (relocate, 25 expert demos, seed 0, 100 iterations, final evaluation): AIRL + masking 73% with 300 against 27% with 0; AIRL vanilla 92% with 300 (90% first at iteration 96) against 0–8% through iteration 69 with 0."""
    disc_input_norm: bool = True
    """Standardise g's and h's inputs with the mean/std of the expert observations they see (not in the thesis; false reproduces it). The masked relocate inputs are 1-8 cm vectors with std 0.01-0.08, so without it the reward networks start nearly flat in them. Measured (relocate, 25 expert demos, 100 iterations, seeds 0-2): AIRL + masking first reached 90% at iterations 55, 48, 53 (without it: never, 91, 92) and ended at 100/99/99% (73/80/96%); AIRL vanilla seed 0 at 62 (96). The dip to 0% after BC remains but lasts 1-4 iterations (without it: about 30). Off for runs resumed from checkpoints saved before it existed (their discriminator keeps identity scaling)."""
    generator_updates_max: Annotated[int, Range(1, 1000)] = 4
    """Generator updates per discriminator update, reached after the ramp (thesis: 4)."""
    generator_ramp_iterations: Annotated[int, Range(1, 1_000_000)] = 150
    """Iterations over which generator updates per discriminator update grow from 1 to the max (thesis: 150)."""
    reward_source: Annotated[str, Choice(*_REWARD_SOURCES)] = "g"
    """Generator reward: `g` = g(s') (state-only, disentangled), `f` = g(s)+γh(s')−h(s), `logit` = f − log π."""
    state_masking: bool = False
    """Thesis 4.4: the reward sees only the task-specific dimensions obs[mask_start:]."""
    mask_start: Annotated[int | None, Range(0, 10_000)] = None
    """First observation dimension the masked reward sees (None: the task's, relocate 30)."""
    normalise_reward: bool = False
    """Thesis 4.1: normalise the learned reward with EMAs of the batch mean and std (eq. 4.6)."""
    norm_beta: Annotated[float, Range(0.0, 1.0)] = 0.005
    """β of the reward normaliser's EMA (thesis: 0.005)."""
    augment: bool = False
    """Thesis 4.2: add copies of the discriminator's samples rotated about z (tasks with a rotation frame)."""
    augment_angle_deg: Annotated[float, Range(0.0, 180.0)] = 25.0
    """Rotation angles are drawn from U(−a, a) degrees (thesis: 25)."""
    augment_copies: Annotated[int, Range(1, 100)] = 5
    """Rotated copies per sample (thesis: 5)."""
    noise_samples: bool = False
    """Thesis A.2/5.6: replace a fraction of the negatives by expert states plus Gaussian noise."""
    noise_fraction: Annotated[float, Range(0.0, 1.0)] = 0.2
    """Fraction of the negatives that are noise samples (thesis: 20%)."""
    noise_std: Annotated[float, Range(0.0, 100.0)] = 1.0
    """Standard deviation of the noise added to the states (thesis: 1.0)."""
    exploration_temperature: Annotated[float, Range(-1.0, 10.0)] = 0.0
    """Thesis eq. 4.8-4.9 base temperature: sampling log σ ← log σ·(1 + 0.95^i·T); 0 is off."""
    temperature_decay: Annotated[float, Range(0.0, 1.0)] = 0.95
    """Per-iteration decay of the exploration temperature (thesis: 0.95)."""


@dataclass(frozen=True)
class GAILConfig(DAPGConfig):
    """Generative adversarial imitation learning, the imitation-only reference: D(s, a) and
    reward −log(1 − D), generator NPG (no BC, no demo term by default)."""

    ALGO: ClassVar[str] = "gail"

    step_size: Annotated[float, Range(1e-6, 10.0)] = 0.1
    """Normalised NPG step δ of the generator: α = sqrt(δ / gᵀF⁻¹g) (thesis A.2: 0.1)."""

    bc_epochs: Annotated[int, Range(0, 10_000)] = 0
    """Behaviour-cloning epochs before the first policy-gradient step (0: none, plain GAIL)."""
    lambda0: Annotated[float, Range(0.0, 1e6)] = 0.0
    """λ0 of the DAPG demo term (0: plain GAIL with an NPG generator)."""
    disc_hidden: Annotated[tuple[int, ...], Range(1, 4096)] = (64, 64)
    """Hidden layer sizes of D(s, a) (ReLU)."""
    disc_lr: Annotated[float, Range(1e-7, 1.0)] = 1e-3
    """Discriminator Adam learning rate."""
    disc_batch_size: Annotated[int, Range(2, 1_000_000)] = 256
    """Expert and policy pairs per discriminator step, each."""
    disc_steps: Annotated[int, Range(1, 100_000)] = 10
    """Discriminator gradient steps per iteration."""
    disc_min_loss: Annotated[float, Range(0.0, 10.0)] = 0.01
    """Skip a discriminator update while its loss on the new batch is below this."""


CONFIG_CLASSES: dict[str, type[_Config]] = {
    cls.ALGO: cls for cls in (BCConfig, NPGConfig, DAPGConfig, AIRLConfig, GAILConfig)}
ALGORITHMS = tuple(CONFIG_CLASSES)

#: Named experiment set-ups (thesis chapter 5): name → (algorithm, field overrides).
PRESETS: dict[str, tuple[str, dict[str, Any]]] = {
    "BC": ("bc", {}),
    "NPG": ("npg", {}),
    "DAPG": ("dapg", {}),
    "AIRL vanilla": ("airl", {}),
    "AIRL + masking": ("airl", {"state_masking": True}),
    "AIRL + normalisation": ("airl", {"normalise_reward": True, "norm_beta": 0.005}),
    "AIRL + augmentation": ("airl", {"augment": True, "augment_angle_deg": 25.0,
                                     "augment_copies": 5}),
    "AIRL + noise samples": ("airl", {"noise_samples": True, "noise_fraction": 0.2,
                                      "noise_std": 1.0}),
    "GAIL": ("gail", {}),
}


def config_class(algo: str) -> type[_Config]:
    """The config class of an algorithm name (bc, npg, dapg, airl, gail)."""
    try:
        return CONFIG_CLASSES[algo]
    except KeyError:
        raise ConfigError(f"unknown algorithm {algo!r}; expected one of {', '.join(ALGORITHMS)}") from None


def make_config(algo: str, overrides: dict[str, Any] | None = None) -> _Config:
    """The algorithm's default config with overrides (validated)."""
    return config_class(algo).from_dict(dict(overrides or {}))


def preset(name: str, overrides: dict[str, Any] | None = None) -> tuple[str, _Config]:
    """(algo, config) of a named preset, with further overrides on top."""
    if name not in PRESETS:
        raise ConfigError(f"unknown preset {name!r}; expected one of {', '.join(map(repr, PRESETS))}")
    algo, values = PRESETS[name]
    return algo, make_config(algo, {**values, **(overrides or {})})


# ============================================================================ field machinery
@dataclass(frozen=True)
class _FieldSpec:
    name: str
    kind: str  # bool, int, float, str, int_tuple
    optional: bool
    default: Any
    doc: str
    range: Range | None
    choices: tuple[str, ...] | None

    def check(self, owner: str, value: Any) -> Any:
        where = f"{owner}.{self.name}"
        if value is None:
            if self.optional:
                return None
            raise ConfigError(f"{where} must not be null")
        if self.kind == "bool":
            if not isinstance(value, bool):
                raise ConfigError(f"{where} must be true or false, got {value!r}")
            return value
        if self.kind == "int":
            if isinstance(value, bool) or not isinstance(value, int | float) or (
                    isinstance(value, float) and not value.is_integer()):
                raise ConfigError(f"{where} must be an integer, got {value!r}")
            value = int(value)
        elif self.kind == "float":
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ConfigError(f"{where} must be a number, got {value!r}")
            value = float(value)
            if not math.isfinite(value):
                raise ConfigError(f"{where} must be finite, got {value!r}")
        elif self.kind == "str":
            if not isinstance(value, str):
                raise ConfigError(f"{where} must be a string, got {value!r}")
            if self.choices and value not in self.choices:
                raise ConfigError(f"{where} must be one of {', '.join(self.choices)}, got {value!r}")
            return value
        elif self.kind == "int_tuple":
            if not isinstance(value, list | tuple) or not value or any(
                    isinstance(v, bool) or not isinstance(v, int) for v in value):
                raise ConfigError(f"{where} must be a non-empty list of integers, got {value!r}")
            value = tuple(int(v) for v in value)
            for v in value:
                self._check_range(where, v)
            return value
        self._check_range(where, value)
        return value

    def _check_range(self, where: str, value: float) -> None:
        r = self.range
        if r is None:
            return
        if (r.min is not None and value < r.min) or (r.max is not None and value > r.max):
            raise ConfigError(f"{where} must be in [{r.min}, {r.max}], got {value!r}")

    def parse(self, owner: str, raw: str) -> Any:
        """A CLI string → a typed value (then checked by the dataclass)."""
        where = f"{owner}.{self.name}"
        if self.optional and raw.lower() in ("none", "null", ""):
            return None
        try:
            if self.kind == "bool":
                low = raw.lower()
                if low in ("1", "true", "yes", "on"):
                    return True
                if low in ("0", "false", "no", "off"):
                    return False
                raise ValueError(raw)
            if self.kind == "int":
                return int(raw)
            if self.kind == "float":
                return float(raw)
            if self.kind == "int_tuple":
                text = raw.strip()
                items = json.loads(text) if text.startswith("[") else [
                    int(p) for p in text.replace("x", ",").split(",") if p.strip()]
                return tuple(int(v) for v in items)
        except (ValueError, json.JSONDecodeError) as exc:
            raise ConfigError(f"{where}: cannot read {raw!r} as {self.kind}") from exc
        return raw

    def schema(self) -> dict[str, Any]:
        json_type = {"bool": "boolean", "int": "integer", "float": "number", "str": "string",
                     "int_tuple": "array"}[self.kind]
        out: dict[str, Any] = {"type": [json_type, "null"] if self.optional else json_type,
                               "default": list(self.default) if isinstance(self.default, tuple)
                               else self.default,
                               "description": self.doc}
        bounds = {}
        if self.range is not None:
            if self.range.min is not None:
                bounds["minimum"] = self.range.min
            if self.range.max is not None:
                bounds["maximum"] = self.range.max
        if self.kind == "int_tuple":
            out["items"] = {"type": "integer", **bounds}
            out["minItems"] = 1
        else:
            out.update(bounds)
        if self.choices:
            out["enum"] = list(self.choices)
        return out


def _class_field_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings (a string expression right after an annotated assignment)."""
    try:
        source = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    node = ast.parse(source).body[0]
    docs: dict[str, str] = {}
    body = getattr(node, "body", [])
    for stmt, nxt in itertools.pairwise(body):
        if (isinstance(stmt, ast.AnnAssign) and isinstance(stmt.target, ast.Name)
                and isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant)
                and isinstance(nxt.value.value, str)):
            docs[stmt.target.id] = " ".join(nxt.value.value.split())
    return docs


@cache
def _field_specs(cls: type) -> dict[str, _FieldSpec]:
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if dataclasses.is_dataclass(klass):
            docs.update(_class_field_docs(klass))
    hints = typing.get_type_hints(cls, include_extras=True)
    specs: dict[str, _FieldSpec] = {}
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        meta: tuple[Any, ...] = ()
        if typing.get_origin(hint) is Annotated:
            hint, *rest = typing.get_args(hint)
            meta = tuple(rest)
        optional = False
        if typing.get_origin(hint) in (Union, types.UnionType):
            args = [a for a in typing.get_args(hint) if a is not type(None)]
            optional = len(args) < len(typing.get_args(hint))
            hint = args[0]
        if hint is bool:
            kind = "bool"
        elif hint is int:
            kind = "int"
        elif hint is float:
            kind = "float"
        elif hint is str:
            kind = "str"
        elif typing.get_origin(hint) is tuple:
            kind = "int_tuple"
        else:
            raise TypeError(f"{cls.__name__}.{f.name}: unsupported config type {hint!r}")
        rng = next((m for m in meta if isinstance(m, Range)), None)
        choice = next((m for m in meta if isinstance(m, Choice)), None)
        specs[f.name] = _FieldSpec(name=f.name, kind=kind, optional=optional, default=f.default,
                                   doc=docs.get(f.name, ""), range=rng,
                                   choices=choice.options if choice else None)
    return specs

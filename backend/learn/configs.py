"""One config class per algorithm: the object shared by the CLI, the REST body and the DB.

Every field carries a one-line docstring right under it (CleanRL style) and, where it has one,
its range (`Field(default, ge=…, le=…)`) or its choices (`Literal[…]`). They are settings
models (`backend.core.settings_model`): from that one declaration come the validation
(ConfigError naming the field and value), `to_dict` / `from_dict` (the JSON stored with a run;
unknown keys rejected by name), `--set key=value` parsing and `json_schema()`, from which the
REST API and the dashboard form are generated. Defaults: DESIGN.md, the thesis's appendix A and
the DAPG paper / mjrl. Must not import torch, FastAPI or the store.
"""

from __future__ import annotations

from typing import Annotated, Any, ClassVar, Literal

from pydantic import Field, model_validator

from backend.core.settings_model import ConfigError, SettingsModel
from backend.learn.maths import DEMO_WEIGHT_FORMS

__all__ = ["ALGORITHMS", "CONFIG_CLASSES", "PRESETS", "AIRLConfig", "BCConfig", "ConfigError",
           "DAPGConfig", "GAILConfig", "GCLConfig", "NPGConfig", "config_class", "make_config",
           "preset"]

#: Hidden layer sizes of an MLP.
LayerSizes = Annotated[tuple[Annotated[int, Field(ge=1, le=4096)], ...], Field(min_length=1)]


# ============================================================================ base
class _Config(SettingsModel):
    """Fields every algorithm has."""

    ALGO: ClassVar[str] = ""

    seed: int = Field(0, ge=0, le=2**31 - 1)
    """Seed of network initialisation, minibatch order and the sampler's episode streams."""
    policy_hidden: LayerSizes = (32, 32)
    """Hidden layer sizes of the Gaussian MLP policy (tanh)."""
    init_log_std: float = Field(0.0, ge=-10.0, le=5.0)
    """Initial log standard deviation of the policy's action noise."""
    min_log_std: float = Field(-3.0, ge=-20.0, le=5.0)
    """Floor of the policy's log standard deviation, applied after every update."""
    eval_episodes: int = Field(25, ge=0, le=10_000)
    """Episodes of the deterministic (mean-action) evaluation per iteration; 0: report the training samples' success."""
    eval_seed: int = Field(1_000_000, ge=0, le=2**31 - 1)
    """Seed of the fixed initial states of the per-iteration evaluation."""
    checkpoint_every: int = Field(5, ge=1, le=100_000)
    """Call the checkpoint callback every this many iterations (and after the last)."""

    @model_validator(mode="after")
    def _log_std_floor_below_start(self) -> _Config:
        if self.min_log_std > self.init_log_std:
            raise ConfigError(f"{type(self).__name__}.min_log_std ({self.min_log_std}) must not "
                              f"exceed init_log_std ({self.init_log_std})", "min_log_std")
        return self

    @classmethod
    def json_schema(cls) -> dict[str, Any]:
        """JSON schema of the config (see SettingsModel.json_schema); `x-algo` names the
        algorithm."""
        return {**super().json_schema(), "x-algo": cls.ALGO}


# ============================================================================ algorithms
class BCConfig(_Config):
    """Behaviour cloning: supervised regression of the demonstrated actions."""

    ALGO: ClassVar[str] = "bc"

    epochs: int = Field(5, ge=1, le=10_000)
    """Passes over the demonstrations (thesis: 5); one epoch is one reported iteration."""
    lr: float = Field(1e-3, ge=1e-7, le=1.0)
    """Adam learning rate (thesis: 1e-3)."""
    batch_size: int = Field(32, ge=1, le=1_000_000)
    """Minibatch size in (state, action) pairs (mjrl: 32)."""
    loss: Literal["mse", "nll"] = "mse"
    """`mse` on the mean action (mjrl) or `nll`, the Gaussian negative log-likelihood (also fits log-std)."""
    log_std_from_data: bool = True
    """With `mse`: set log σ = log(std of the demonstrated actions) after training (mjrl's set_variance_with_data)."""


class NPGConfig(_Config):
    """Natural policy gradient on the task's reward (Kakade 2002; Rajeswaran et al. 2017)."""

    ALGO: ClassVar[str] = "npg"

    iterations: int = Field(100, ge=1, le=100_000)
    """Policy updates (each from a fresh batch of trajectories)."""
    trajectories: int = Field(200, ge=1, le=100_000)
    """Trajectories sampled per iteration (thesis: 200)."""
    step_size: float = Field(0.1, ge=1e-6, le=10.0)
    """Normalised NPG step δ: α = sqrt(δ / gᵀF⁻¹g), a quadratic KL estimate of δ/2 per step; δ is mjrl's `normalized_step_size` as its NPG/DAPG use it (thesis: 0.1)."""
    cg_iters: int = Field(10, ge=1, le=1000)
    """Conjugate-gradient iterations for F⁻¹g."""
    damping: float = Field(1e-4, ge=0.0, le=10.0)
    """Damping added to the Fisher matrix: (F + damping·I) x = g."""
    gamma: float = Field(0.995, ge=0.0, le=1.0)
    """Discount factor."""
    gae_lambda: float = Field(0.97, ge=0.0, le=1.0)
    """GAE λ."""
    vf_hidden: LayerSizes = (128, 128)
    """Hidden layer sizes of the value MLP (ReLU; mjrl's MLP baseline)."""
    vf_epochs: int = Field(2, ge=0, le=1000)
    """Value-function epochs per iteration (thesis: 2)."""
    vf_batch_size: int = Field(64, ge=1, le=1_000_000)
    """Value-function minibatch size (thesis: 64)."""
    vf_lr: float = Field(1e-3, ge=1e-7, le=1.0)
    """Value-function Adam learning rate (thesis: 1e-3)."""
    vf_weight_decay: float = Field(1e-3, ge=0.0, le=1.0)
    """Value-function Adam weight decay (L2): mjrl's MLPBaseline reg_coef=1e-3 in the DAPG job script and the thesis code."""


class DAPGConfig(NPGConfig):
    """Demo-augmented policy gradient: BC pre-training, then NPG with a decaying demo term."""

    ALGO: ClassVar[str] = "dapg"

    step_size: float = Field(0.05, ge=1e-6, le=10.0)
    """Normalised NPG step δ: α = sqrt(δ / gᵀF⁻¹g). DAPG's released config (hand_dapg dapg.txt rl_step_size 0.05; mjrl's DAPG takes 2·kl_dist = normalized_step_size as δ), half the thesis's 0.1 (on the door human demos, seed 0, δ 0.1 settled on hovering at the handle with the latch shut; δ 0.05 learned to open the door)."""

    bc_epochs: int = Field(5, ge=0, le=10_000)
    """Behaviour-cloning epochs before the first policy-gradient step (0: none)."""
    bc_lr: float = Field(1e-3, ge=1e-7, le=1.0)
    """Behaviour-cloning Adam learning rate."""
    bc_batch_size: int = Field(32, ge=1, le=1_000_000)
    """Behaviour-cloning minibatch size."""
    bc_transforms: bool = True
    """Normalise policy inputs/outputs with the demos' mean/std and set log σ = log(std of the demo actions) before BC, as the released DAPG job script does (BC(set_transforms=False) then compute/set_transformations and set_variance_with_data explicitly); off: raw inputs, log σ stays at init_log_std."""
    lambda0: float = Field(0.01, ge=0.0, le=1e6)
    """λ0 of the demo weight w = λ0·λ1^k (released DAPG config and thesis code: 1e-2 with the `constant` form; the paper's `max_advantage` form is quoted with 0.1); 0 turns the demo term off."""
    lambda1: float = Field(0.95, ge=0.0, le=1.0)
    """λ1, the per-iteration decay of the demo weight (DAPG paper and released config: 0.95; thesis code 0.99). 1 keeps the weight at λ0, as an earlier mjrl DAPG ran (its iteration counter never advanced); on the door human demos that was not faster: seed 2 rose sooner, seeds 1 and 5 later, seed 0 alike over 30 iterations."""
    demo_weight_form: Literal[DEMO_WEIGHT_FORMS] = "constant"
    """`constant`: w = λ0·λ1^k against unit-std advantages (mjrl's DAPG: all_adv = 1e-2·[A/std(A), w]; the released code the door policy came from); `max_advantage`: w = λ0·λ1^k·max A (paper eq. 6; with λ0 0.1 its demo term is 40-200× stronger, shrinks log σ and keeps the policy on the slow BC solution)."""


class AIRLConfig(DAPGConfig):
    """Adversarial IRL (state-only reward g and shaping h), generator DAPG on the learned reward,
    with the thesis's extensions as switches."""

    ALGO: ClassVar[str] = "airl"

    step_size: float = Field(0.1, ge=1e-6, le=10.0)
    """Normalised NPG step δ of the generator: α = sqrt(δ / gᵀF⁻¹g) (thesis A.2 and its code: 0.1)."""

    disc_hidden: LayerSizes = (64, 64)
    """Hidden layer sizes of g(s) and h(s) (ReLU; thesis: 2×64)."""
    disc_lr: float = Field(1e-3, ge=1e-7, le=1.0)
    """Discriminator Adam learning rate (thesis: 1e-3)."""
    disc_batch_size: int = Field(256, ge=2, le=1_000_000)
    """Expert and policy transitions per discriminator step, each (thesis: 256)."""
    disc_steps: int = Field(10, ge=1, le=100_000)
    """Discriminator gradient steps per discriminator update (AIRL code: 10)."""
    disc_min_loss: float = Field(0.01, ge=0.0, le=10.0)
    """Skip a discriminator update while its loss on the new batch is below this (thesis: 0.01)."""
    disc_warmup_steps: int = Field(300, ge=0, le=1_000_000)
    """Extra discriminator steps in the first iteration's update (not in the thesis; 0 reproduces it). After BC the generator gives the demo actions a far higher log π than its own samples (+25 against +11 nats on relocate), so f must first grow by that much; at disc_steps per iteration that takes ~15 iterations, in which the normalised generator steps follow a reward that is still noise and walk the policy off its BC start. Measured before disc_input_norm existed (relocate, 25 expert demos, seed 0, 100 iterations, final evaluation): AIRL + masking 73% with 300 against 27% with 0; AIRL vanilla 92% with 300 (90% first at iteration 96) against 0–8% through iteration 69 with 0."""
    disc_input_norm: bool = True
    """Standardise g's and h's inputs with the mean/std of the expert observations they see (not in the thesis; false reproduces it). The masked relocate inputs are 1-8 cm vectors with std 0.01-0.08, so without it the reward networks start nearly flat in them. Measured (relocate, 25 expert demos, 100 iterations, seeds 0-2): AIRL + masking first reached 90% at iterations 55, 48, 53 (without it: never, 91, 92) and ended at 100/99/99% (73/80/96%); AIRL vanilla seed 0 at 62 (96). The dip to 0% after BC remains but lasts 1-4 iterations (without it: about 30). Off for runs resumed from checkpoints saved before it existed (their discriminator keeps identity scaling)."""
    disc_policy_term: Literal["log_pi", "none"] = "log_pi"
    """`log_pi`: AIRL's D = e^f / (e^f + π(a|s)), logit f − log π (the thesis); `none`: D = σ(f(s, s')), a discriminator of state transitions only (not in the thesis; with it D no longer has to overcome the ~8 nats by which the BC policy prefers its own jittery samples' log π to the demo actions'). Measured alone on demonstrator seed 7's 25 relocate recordings (AIRL + masking, training seed 0): D separates the classes more easily (mean D 0.85 on demos, 0.15 on the policy) and its reward follows the true one less (r 0.15); the training return did not rise in 9 iterations. With disc_grad_penalty 1 it is the "AIRL for recordings" preset: on 25 recordings of each of two demonstrator seeds, three training seeds each, 150 iterations, final mean-action success (100 episodes) 0.31-0.68 (medians 0.64 and 0.42), where AIRL + masking stayed at 0 %; short of the 70 % asked for and of DAPG on the same demos (docs/demonstrating.md)."""
    disc_grad_penalty: float = Field(0.0, ge=0.0, le=1e4)
    """Weight of a zero-centred gradient penalty E‖∇ₓ logit‖² at interpolates of expert and policy inputs, x as g and h see it (standardised with disc_input_norm) (not in the thesis; 0 is off; DAC uses 10 on its inputs). Measured on demonstrator seed 7's 25 relocate recordings (AIRL + masking, training seed 0): 10 on the raw observation flattened the reward (std 0.002) within 6 iterations; 1 in the standardised inputs with disc_policy_term none kept D near 0.53/0.47 and raised the training return from −4.9 to +29 by iteration 29 (AIRL + masking alone, same demos and seed: at most 9.8 in 150 iterations), 10 % evaluation success at 32."""
    progress_ranking: float = Field(0.0, ge=0.0, le=1e4)
    """Weight of a progress-ranking term in the discriminator's loss (not in the thesis; 0 is off): g of a later state of a successful demo should exceed g of an earlier one (Bradley–Terry, as T-REX), so g rises from start to goal along the demos and not only where the policy is not. Measured with AIRL + masking on demonstrator seed 7's recordings (training seed 0): 1 ordered 88-93 % of the pairs and raised the training return to +2.9 by iteration 36, slower than the gradient penalty; with the penalty and the state-only D on top it was no faster over 12 iterations."""
    progress_min_gap: int = Field(10, ge=1, le=10_000)
    """Least number of steps between the two states of a progress-ranking pair."""
    generator_updates_max: int = Field(4, ge=1, le=1000)
    """Generator updates per discriminator update, reached after the ramp (thesis: 4)."""
    generator_ramp_iterations: int = Field(150, ge=1, le=1_000_000)
    """Iterations over which generator updates per discriminator update grow from 1 to the max (thesis: 150)."""
    reward_source: Literal["g", "f", "logit"] = "g"
    """Generator reward: `g` = g(s') (state-only, disentangled), `f` = g(s)+γh(s')−h(s), `logit` = f − log π."""
    state_masking: bool = False
    """Thesis 4.4: the reward sees only the task-specific dimensions obs[mask_start:]."""
    mask_start: int | None = Field(None, ge=0, le=10_000)
    """First observation dimension the masked reward sees (None: the task's, relocate 30)."""
    normalise_reward: bool = False
    """Thesis 4.1: normalise the learned reward with EMAs of the batch mean and std (eq. 4.6)."""
    norm_beta: float = Field(0.005, ge=0.0, le=1.0)
    """β of the reward normaliser's EMA (thesis: 0.005)."""
    augment: bool = False
    """Thesis 4.2: add copies of the discriminator's samples rotated about z (tasks with a rotation frame)."""
    augment_angle_deg: float = Field(25.0, ge=0.0, le=180.0)
    """Rotation angles are drawn from U(−a, a) degrees (thesis: 25)."""
    augment_copies: int = Field(5, ge=1, le=100)
    """Rotated copies per sample (thesis: 5)."""
    noise_samples: bool = False
    """Thesis A.2/5.6: replace a fraction of the negatives by expert states plus Gaussian noise."""
    noise_fraction: float = Field(0.2, ge=0.0, le=1.0)
    """Fraction of the negatives that are noise samples (thesis: 20%)."""
    noise_std: float = Field(1.0, ge=0.0, le=100.0)
    """Standard deviation of the noise added to the states (thesis: 1.0)."""
    exploration_temperature: float = Field(0.0, ge=-1.0, le=10.0)
    """Thesis eq. 4.8-4.9 base temperature: sampling log σ ← log σ·(1 + 0.95^i·T); 0 is off."""
    temperature_decay: float = Field(0.95, ge=0.0, le=1.0)
    """Per-iteration decay of the exploration temperature (thesis: 0.95)."""


class GAILConfig(DAPGConfig):
    """Generative adversarial imitation learning, the imitation-only reference: D(s, a) and
    reward −log(1 − D), generator NPG (no BC, no demo term by default)."""

    ALGO: ClassVar[str] = "gail"

    step_size: float = Field(0.1, ge=1e-6, le=10.0)
    """Normalised NPG step δ of the generator: α = sqrt(δ / gᵀF⁻¹g) (thesis A.2: 0.1)."""

    bc_epochs: int = Field(0, ge=0, le=10_000)
    """Behaviour-cloning epochs before the first policy-gradient step (0: none, plain GAIL)."""
    lambda0: float = Field(0.0, ge=0.0, le=1e6)
    """λ0 of the DAPG demo term (0: plain GAIL with an NPG generator)."""
    disc_hidden: LayerSizes = (64, 64)
    """Hidden layer sizes of D(s, a) (ReLU)."""
    disc_lr: float = Field(1e-3, ge=1e-7, le=1.0)
    """Discriminator Adam learning rate."""
    disc_batch_size: int = Field(256, ge=2, le=1_000_000)
    """Expert and policy pairs per discriminator step, each."""
    disc_steps: int = Field(10, ge=1, le=100_000)
    """Discriminator gradient steps per iteration."""
    disc_min_loss: float = Field(0.01, ge=0.0, le=10.0)
    """Skip a discriminator update while its loss on the new batch is below this."""


class GCLConfig(DAPGConfig):
    """Guided cost learning (Finn et al. 2016): a learned state cost c(s), the importance-
    weighted sample estimate of the partition function over the policy's trajectories and the
    demos, generator DAPG on −c (as the thesis's AIRL)."""

    ALGO: ClassVar[str] = "gcl"

    step_size: float = Field(0.1, ge=1e-6, le=10.0)
    """Normalised NPG step δ of the generator (as AIRL's: 0.1)."""

    cost_hidden: LayerSizes = (64, 64)
    """Hidden layer sizes of the cost c(s) (ReLU; as AIRL's g)."""
    cost_lr: float = Field(1e-3, ge=1e-7, le=1.0)
    """Cost Adam learning rate."""
    cost_steps: int = Field(10, ge=1, le=100_000)
    """Cost gradient steps per iteration."""
    cost_warmup_steps: int = Field(100, ge=0, le=1_000_000)
    """Extra cost steps in the first iteration (the BC policy's samples against the demos before the first generator step; as AIRL's disc_warmup_steps)."""
    demo_batch: int = Field(16, ge=1, le=100_000)
    """Demo trajectories per cost step (N of eq. 3.2)."""
    sample_batch: int = Field(32, ge=1, le=100_000)
    """Policy trajectories per cost step (the demo batch joins them as background samples: M = sample_batch + demo_batch)."""
    lcr_weight: float = Field(0.0, ge=0.0, le=1e6)
    """Weight of the local-constant-rate regulariser (the paper's lcr, eq. 6: squared second differences of the cost along every trajectory); 0 is off."""
    mono_weight: float = Field(0.0, ge=0.0, le=1e6)
    """Weight of the monotonic regulariser (the paper's mono, eq. 7: the cost should fall along the demos by at least 1 per step, squared hinge); 0 is off."""
    state_masking: bool = False
    """The cost sees only the task-specific dimensions obs[mask_start:] (as AIRL's thesis 4.4)."""
    mask_start: int | None = Field(None, ge=0, le=10_000)
    """First observation dimension the masked cost sees (None: the task's, relocate 30)."""
    cost_input_norm: bool = True
    """Standardise the cost's inputs with the demos' mean/std (as AIRL's disc_input_norm)."""
    normalise_reward: bool = False
    """Normalise −c with EMAs of the batch mean and std (thesis eq. 4.6)."""
    norm_beta: float = Field(0.005, ge=0.0, le=1.0)
    """β of the reward normaliser's EMA."""


CONFIG_CLASSES: dict[str, type[_Config]] = {
    cls.ALGO: cls for cls in (BCConfig, NPGConfig, DAPGConfig, AIRLConfig, GAILConfig,
                              GCLConfig)}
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
    # Not in the thesis: masking, a discriminator of state transitions only and a gradient
    # penalty, for demos a person records (docs/demonstrating.md, "AIRL from recordings").
    "AIRL for recordings": ("airl", {"state_masking": True, "disc_policy_term": "none",
                                     "disc_grad_penalty": 1.0}),
    "GAIL": ("gail", {}),
    "GCL": ("gcl", {}),
}


def config_class(algo: str) -> type[_Config]:
    """The config class of an algorithm name (bc, npg, dapg, airl, gail, gcl)."""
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

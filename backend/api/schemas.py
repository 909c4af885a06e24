"""Pydantic request/response models of the REST API (Create / Update / Public split)."""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from backend.core.settings_model import request_model
from backend.store.db import SQLITE_INT_MAX
from backend.studio.settings import SessionSettings

RunStatus = Literal["queued", "running", "succeeded", "failed", "cancelled"]


class RunCreate(BaseModel):
    """Launch one run per seed of one configuration (they share a group)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={"examples": [
        {"preset": "DAPG", "task": "door", "demos": "all", "seeds": [0, 1],
         "config": {"iterations": 40}},
        {"algo": "airl", "task": "relocate", "demos": "source:policy",
         "config": {"state_masking": True, "iterations": 100}, "seeds": [0]},
    ]})

    algo: str | None = Field(None, description="bc, npg, dapg, airl or gail (or give a preset)")
    preset: str | None = Field(None, description="named set-up from GET /api/algorithms, e.g. 'AIRL + masking'")
    task: str = Field(..., description="relocate, door, hammer or pen")
    config: dict[str, Any] = Field(default_factory=dict,
                                   description="overrides of the algorithm's config fields")
    task_overrides: dict[str, Any] = Field(default_factory=dict,
                                           description="overrides of the task's MDP settings (e.g. "
                                                       "horizon; control: position or velocity, "
                                                       "GET /api/settings)")
    demos: str | None = Field("all", description="demo selector: all, ids:1,2, tag:NAME, source:NAME, "
                                                  "demonstrator:NAME, success (join with +); only "
                                                  "demos of the run's control mode are selected")
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1, max_length=32,
                             description="one run per seed")
    name: str = Field("", max_length=200, description="free-text label")
    backend: Literal["any", "local", "ray"] = Field("any", description="which workers may run it")
    tags: list[str] = Field(default_factory=list, max_length=32,
                            description="labels to filter runs by (GET /api/runs?tag=...)")
    notes: str = Field("", max_length=10_000, description="free text shown on the run page")


class RunUpdate(BaseModel):
    """Rename a run, replace its tags or its notes (any status)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    name: str | None = Field(None, max_length=200)
    tags: list[str] | None = Field(None, max_length=32, description="replaces the run's tags")
    notes: str | None = Field(None, max_length=10_000)


class RunPublic(BaseModel):
    id: int
    name: str
    algo: str
    task: str
    preset: str | None
    group_id: str
    seed: int
    status: RunStatus
    config: dict[str, Any]
    task_overrides: dict[str, Any]
    demo_selector: str | None
    demo_ids: list[int]
    backend: str = Field(description="any, local or ray (executed by workers), or external "
                                      "(recorded by a script through POST /api/runs/record or "
                                      "by `dexstudio train`)")
    owner: str
    tags: list[str]
    notes: str
    worker_id: str | None
    attempts: int
    cancel_requested: bool
    iterations: int
    iteration: int = Field(description="last completed iteration (-1: none)")
    progress: float = Field(description="fraction of iterations done")
    checkpoint_iteration: int
    best_success: float | None
    last_success: float | None
    reward_maps: bool = Field(description="whether the run writes reward maps "
                                          "(GET /api/runs/{id}/reward-map): AIRL on relocate")
    error: str | None
    created_at: str
    started_at: str | None
    finished_at: str | None
    updated_at: str | None
    experiment_id: int | None = Field(None, description="the experiment that queued it "
                                                        "(GET /api/experiments/{id})")
    variant: str = Field("", description="its variant in that experiment")
    reward_of: dict[str, Any] | None = Field(
        None, description="fixed-reward runs (thesis 5.7): the AIRL/GAIL run whose frozen "
                          "learned reward this NPG run trains on — `run_id` and, until a "
                          "worker starts it, `iteration` as asked (null: the source's "
                          "last); once started, `requested_iteration` (as asked), "
                          "`iteration` (the one used), `reward` (what the reward is), "
                          "`algo`, `norm_mu`/`norm_sigma`. Its curves report the true task "
                          "return and success.")


class FixedRewardCreate(BaseModel):
    """Train NPG from scratch on a run's frozen learned reward (thesis 5.7, Table 5.1)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={"examples": [
        {"iterations": 10, "seeds": [0, 1]}, {"iteration": 40, "iterations": 10}]})

    iteration: int | None = Field(None, ge=0, le=SQLITE_INT_MAX,
                                  description="the source run's checkpoint iteration whose "
                                              "reward to use (default: its last)")
    iterations: int = Field(10, ge=1, le=100_000,
                            description="NPG iterations (thesis Table 5.1: 10)")
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1, max_length=32,
                             description="one run per seed")
    config: dict[str, Any] = Field(default_factory=dict,
                                   description="overrides of the NPG config fields")
    name: str = Field("", max_length=200)
    tags: list[str] = Field(default_factory=list, max_length=32)


class FixedRewardInfo(BaseModel):
    """One run in Table 5.1's terms (thesis 5.7): as a source, the checkpoints a fresh
    policy can be trained on; as a fixed-reward run (or a control on the task's reward), its
    figures so far."""

    run_id: int
    reward_iterations: list[int] = Field(
        description="AIRL/GAIL runs: the checkpoint iterations whose learned reward "
                    "`POST /api/runs/{id}/fixed-reward` can train on (`iteration`); empty for "
                    "runs that learn no reward")
    figure: float | None = Field(description="Table 5.1's figure of this run: the mean over "
                                             "its iterations of the batch's best true "
                                             "episode return (None: no true returns yet)")
    best_mean_return: float | None = Field(description="the best per-iteration mean true "
                                                       "return (the sentence's other reading)")
    iterations: int = Field(description="iterations the figure is over (those with a true "
                                        "return)")


def _not_blank(value: str) -> str:
    if not value.strip():
        raise ValueError(f"name must not be blank, got {value!r}")
    return value


#: A name that shows: spaces alone label no curve or table row.
ShownName = Annotated[str, AfterValidator(_not_blank)]


class ExperimentVariant(BaseModel):
    """One configuration of an experiment: a preset and/or algorithm with config overrides,
    or a fixed-reward evaluation of another variant's learned reward."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    name: ShownName = Field(..., min_length=1, max_length=64,
                            description="label of its curves and table row")
    preset: str | None = Field(None, description="named set-up (GET /api/algorithms)")
    algo: str | None = Field(None, description="algorithm, if no preset")
    config: dict[str, Any] = Field(default_factory=dict,
                                   description="config overrides (on top of the experiment's)")
    demos: str | None = Field(None, description="demo selector for this variant (default: "
                                                "the experiment's)")
    iterations: int | None = Field(None, ge=1, le=100_000,
                                   description="iterations (BC: epochs); default the "
                                               "experiment's, 10 for fixed-reward variants")
    fixed_reward_of: str | None = Field(
        None, description="name of an AIRL/GAIL variant of this experiment: each of its runs "
                          "gets a run that trains NPG from scratch on its frozen learned "
                          "reward (same task and seed, unless `seeds` is given), queued now "
                          "and started when that run has finished (thesis 5.7, Table 5.1)")
    seeds: list[int] | None = Field(
        None, min_length=1, max_length=32,
        description="this variant's seeds instead of the experiment's; for a fixed-reward "
                    "variant the fresh policy's seeds, each used on every run of the source "
                    "variant (2 source seeds x 4 seeds = 8 runs): Table 5.1's figure rests on "
                    "a batch's luckiest episode, so one policy seed per reward tells little")
    reward_iteration: int | None = Field(None, ge=0, le=SQLITE_INT_MAX,
                                         description="fixed-reward variants: the source "
                                                     "run's checkpoint iteration (default: "
                                                     "its last); the run starts as soon as "
                                                     "the source has kept that reward")
    thesis: dict[str, float] = Field(
        default_factory=dict,
        description="the thesis's value per task of this variant's headline figure (Table "
                    "5.1's return for fixed-reward variants), shown beside ours")
    return_figures: bool = Field(
        False, description="report Table 5.1's return statistics for this variant's runs too "
                           "(fixed-reward variants always have them): for a control, e.g. "
                           "NPG from scratch on the task's own reward for the same 10 "
                           "iterations, which shows what a perfect reward reaches under the "
                           "same protocol")


class ExperimentCreate(BaseModel):
    """A named sweep: every variant on every task with every seed (a variant may have its
    own), as ordinary queued runs (one group per variant and task)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={"examples": [{
        "name": "masking vs vanilla", "tasks": ["relocate"], "seeds": [0, 1, 2],
        "demos": "source:policy", "iterations": 100,
        "variants": [{"name": "vanilla", "preset": "AIRL vanilla"},
                     {"name": "masking", "preset": "AIRL + masking"}]}]})

    name: ShownName = Field(..., min_length=1, max_length=200)
    description: str = Field("", max_length=10_000)
    tasks: list[str] = Field(..., min_length=1, max_length=4,
                             description="relocate, door, hammer, pen")
    seeds: list[int] = Field(default_factory=lambda: [0], min_length=1, max_length=32)
    demos: str | dict[str, str] = Field(
        "all", description="demo selector, or one per task ({\"relocate\": \"source:policy\"})")
    iterations: int | None = Field(None, ge=1, le=100_000,
                                   description="iterations (BC: epochs) of every training "
                                               "variant unless it says otherwise")
    config: dict[str, Any] = Field(default_factory=dict,
                                   description="config overrides of every training variant")
    task_config: dict[str, dict[str, Any]] = Field(
        default_factory=dict, description="config overrides per task for the training "
                                          "variants, e.g. {\"pen\": {\"bc_epochs\": 1}}")
    task_overrides: dict[str, Any] = Field(default_factory=dict,
                                           description="MDP overrides (e.g. horizon)")
    variants: list[ExperimentVariant] = Field(..., min_length=1, max_length=20)
    backend: Literal["any", "local", "ray"] = "any"
    tags: list[str] = Field(default_factory=list, max_length=16,
                            description="tags of every run (its runs also carry the "
                                        "experiment's id: `GET /api/runs?experiment={id}`)")


class ExperimentPublic(BaseModel):
    id: int
    name: str
    owner: str
    created_at: str
    spec: dict[str, Any] = Field(description="the experiment as launched")
    status_counts: dict[str, int] = Field(description="its runs per status")
    runs: int


class ExperimentLaunched(ExperimentPublic):
    run_ids: list[int]


class PlannedRunPublic(BaseModel):
    variant: str
    task: str
    seed: int = Field(description="the run's seed (a fixed-reward run's: the fresh policy's)")
    algo: str
    preset: str | None
    iterations: int
    fixed_reward_of: str | None = Field(None, description="the variant whose reward it trains on")
    reward_source_seed: int | None = Field(None, description="the seed of that variant's run "
                                                             "whose reward it trains on")


class ExperimentPlan(BaseModel):
    dry_run: bool = True
    count: int = Field(description="runs that launching it would queue")
    runs: list[PlannedRunPublic]


class ExperimentFile(BaseModel):
    file: str = Field(description="file name under the shipped experiments/ folder")
    name: str
    description: str
    spec: dict[str, Any]


class RunLaunched(BaseModel):
    group_id: str
    runs: list[RunPublic]


class RunList(BaseModel):
    runs: list[RunPublic]
    count: int


class AlgorithmInfo(BaseModel):
    algo: str
    description: str
    config_schema: dict[str, Any] = Field(description="JSON schema: type, default, description, "
                                                      "minimum/maximum or enum per field")
    needs_demos: bool


class PresetInfo(BaseModel):
    name: str
    algo: str
    overrides: dict[str, Any]


class AlgorithmCatalogue(BaseModel):
    algorithms: list[AlgorithmInfo]
    presets: list[PresetInfo]
    tasks: list[str]


class LogLine(BaseModel):
    id: int
    ts: float
    level: str
    message: str


class RunVideoInfo(BaseModel):
    """Whether a run has its evaluation video, and what it shows (or why there is none)."""

    model_config = ConfigDict(json_schema_extra={"examples": [{
        "run_id": 4, "available": True, "reason": None, "url": "/api/runs/4/video",
        "iteration": 5, "episodes": 2, "successes": [True, False], "returns": [812.4, 95.1],
        "seed": 1000000, "frames": 200, "fps": 50.0, "width": 320, "height": 240,
        "camera": "studio"}]})

    run_id: int
    available: bool
    reason: str | None = Field(None, description="why there is no video (not finished, "
                                                 "failed or cancelled, rendering failed: how)")
    url: str | None = Field(None, description="where the WebM is, when available")
    iteration: int | None = Field(None, description="the final policy's iteration")
    episodes: int | None = None
    successes: list[bool] = Field(default_factory=list,
                                  description="per episode, by the task's success rule")
    returns: list[float] = Field(default_factory=list, description="per episode, true return")
    seed: int | None = Field(None, description="the initial states' seed (the run's eval_seed)")
    frames: int | None = None
    fps: float | None = None
    width: int | None = None
    height: int | None = None
    camera: str | None = None


# ====================================================================== studio


# The studio's request bodies are made of SessionSettings' fields (types, ranges, docs
# declared once there); control_rate_hz and scene_rate_hz are server settings.
_SESSION_FIELDS = ("task", "demonstrator", "input_source", "control_mode", "pso_enabled", "pso",
                   "seed", "max_record_steps")
SessionCreate = request_model(
    SessionSettings, "SessionCreate", _SESSION_FIELDS,
    doc="A new studio session (each browser page gets its own).",
    examples=[{"task": "relocate", "demonstrator": "alice", "input_source": "webcam",
               "pso_enabled": True, "seed": 3}])
SessionUpdate = request_model(
    SessionSettings, "SessionUpdate", [f for f in _SESSION_FIELDS if f != "seed"], partial=True,
    doc="Settings to change (omitted fields keep their value); refused while recording. "
        "A new seed comes with a reset (POST …/reset).",
    examples=[{"input_source": "teleop"}, {"pso_enabled": True, "pso": {"n_particles": 16}}])


class RealTimePublic(BaseModel):
    """Whether the control loop keeps the MDP's real time (backend/studio/tracking.py)."""

    factor: float | None = Field(description="measured control rate / the session's control "
                                             "rate; below 1 the hand moves in slow motion")
    target_hz: float = Field(description="the control rate asked for (100: real time)")
    behind: bool = Field(description="the rate has stayed under 95 % of the target for 1 s "
                                     "(the page then says so)")
    behind_s: float = Field(description="for how long it has been under, seconds")


class SessionPublic(BaseModel):
    """A session's settings and live status."""

    id: str
    mode: Literal["live", "playback", "watch"]
    settings: dict[str, Any]
    step: int = Field(description="control steps since the last reset")
    goal: bool
    goal_steps: int
    success: bool
    palm_object_m: float = Field(description="hand–object distance, metres")
    pso_active: bool
    control_rate_hz: float
    real_time: RealTimePublic
    keypoint_rate_hz: float
    frames_accepted: int
    frames_superseded: int = Field(description="frames replaced by a newer one before a tick used them")
    frames_rejected: int
    recording: dict[str, Any]
    viewers: int = Field(description="viser clients showing this session")
    sockets: int = Field(description="keypoint sockets connected")
    last_error: str | None = Field(description="last failure of the control loop, if any")
    live_error: str | None = Field(description="why live input is unavailable for this task")
    playback: dict[str, Any] | None
    watch: dict[str, Any] | None
    tracking: Literal["none", "ok", "low_confidence", "lost", "teleop"] = Field(
        description="the tracked hand: no frame yet, fine, low landmark confidence (< 0.5 "
                    "mean), lost (no frame for 0.5 s), or teleoperated")
    tracking_error_mm: float | None = Field(
        description="mean distance of the robot's fingertips from the tracked ones (the "
                    "retargeting error), millimetres")
    viser_url: str = Field(description="page of viser's client for this session (relative)")
    keypoint_ws: str = Field(description="keypoint WebSocket path of this session")


class ResetRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    seed: int | None = Field(None, ge=0, le=2**63 - 2, description="default: the session's seed + 1")


class ResetResult(BaseModel):
    seed: int
    init_state: dict[str, list[float]] = Field(description="DAPG init_state_dict")


class RecordingStatus(BaseModel):
    state: Literal["idle", "recording", "stopped"]
    steps: int
    goal_steps: int
    max_steps: int
    pso_steps: int
    success: bool = Field(False, description="the recorded steps meet the task's success rule")
    dropped_steps: int | None = None
    quality: dict[str, Any] | None = Field(None, description=(
        "after a stop: the take's quality report (verdict good | trim | re-record, summary, "
        "checks with hints), what GET /api/demos/{id} will say once it is saved"))


class SaveRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    tags: list[str] = Field(default_factory=list, max_length=32)
    notes: str = Field("", max_length=10_000)


class SaveResult(BaseModel):
    demo_id: int = Field(description="id of the stored demo (GET /api/demos/{id})")
    steps: int
    quality: dict[str, Any] | None = Field(None, description="the stored demo's quality report")


class TeleopRequest(BaseModel):
    """Teleoperation input (the viser wrist gizmo sets the same)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, json_schema_extra={"examples": [
        {"position": [0.0, -0.2, 0.15], "grasp": 0.8}]})

    position: tuple[float, float, float] | None = Field(None, description="wrist, world metres")
    wxyz: tuple[float, float, float, float] | None = Field(None, description="wrist orientation")
    grasp: float | None = Field(None, ge=0.0, le=1.0, description="0 open … 1 closed")


class PlaybackRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    demo_id: int = Field(..., ge=1, le=SQLITE_INT_MAX)


class SeekRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    step: int = Field(..., ge=0, le=SQLITE_INT_MAX)


class PlayRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    playing: bool


class WatchRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    run_id: int = Field(..., ge=1, le=SQLITE_INT_MAX)
    which: Literal["final", "best", "latest"] = "final"
    seed: int | None = Field(None, ge=0, le=2**63 - 1)


class RewardFieldRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    run_id: int | None = Field(None, ge=1, le=SQLITE_INT_MAX,
                               description="null hides the field")


class CalibrateRequest(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)
    seconds: float = Field(2.0, ge=0.2, le=10.0,
                           description="use the tracked frames of the last this many seconds")


class CalibrationResult(BaseModel):
    demonstrator: str = Field(description="whose calibration was measured and stored")
    scale: float = Field(description="robot / human palm size, applied about the wrist")
    finger_scale: dict[str, float] = Field(description="per finger, robot / scaled human length")
    human_palm_m: float | None = Field(description="the demonstrator's palm size, metres")
    frames: int = Field(description="frames of the capture used")
    spread_mm: float = Field(description="how still the hand was: median landmark std, mm")
    stored: bool = Field(description="stored for the demonstrator (used by later sessions)")
    version: int

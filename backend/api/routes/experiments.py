"""Experiments: launch a named sweep (tasks × variants × seeds) as ordinary queued runs, list
them, read one, its report (curves mean ± std per variant, the table, CSV/JSON), and the
experiment files shipped in the repository's `experiments/` folder.

`plan_experiment` turns an experiment into the runs to queue with the same validation as
`POST /api/runs` (`build_specs`), each error a 422 naming the field of the experiment that
caused it; the CLI (`dexstudio experiments launch`) and `benchmarks/experiments.py` use it too.
"""

from __future__ import annotations

import copy
import logging
from typing import Annotated, Any, Literal

from fastapi import Depends, HTTPException, Query, Request, Response, status
from fastapi.responses import JSONResponse

from backend.api.auth import require
from backend.api.deps import QueryCount, RowId, StoreDep
from backend.api.errors import invalid
from backend.api.routes.runs import build_specs, check_run_cap
from backend.api.schemas import (
    ExperimentCreate,
    ExperimentFile,
    ExperimentLaunched,
    ExperimentPlan,
    ExperimentPublic,
    ExperimentVariant,
    PlannedRunPublic,
    RunCreate,
)
from backend.api.strict import finite_dumps, strict_router
from backend.core.config import experiments_dir
from backend.core.strict_json import strict_loads
from backend.store import ExperimentRecord, PlannedRun
from backend.store.reports import experiment_report, table_csv

log = logging.getLogger(__name__)

router = strict_router(tags=["experiments"], dependencies=[Depends(require("researcher"))])

#: NPG iterations of a fixed-reward variant unless it says otherwise (thesis Table 5.1).
FIXED_REWARD_ITERATIONS = 10
#: Where the per-token queue cap's 422 points for an experiment (no one seeds list is to
#: blame), and what to do about it.
EXPERIMENT_CAP = (["body"], "fewer seeds or variants, or raise DEXSTUDIO_MAX_QUEUED_RUNS_PER_TOKEN")
#: Runs one experiment may queue: 20 variants × 4 tasks × 32 seeds, the most it could be
#: before fixed-reward variants could multiply their seeds by their source's.
MAX_EXPERIMENT_RUNS = 2560


def _variant_algo(variant: ExperimentVariant) -> str | None:
    from backend.learn.configs import PRESETS

    if variant.preset is not None and variant.preset in PRESETS:
        return PRESETS[variant.preset][0]
    return variant.algo


def _seeds_field(body: ExperimentCreate, index: int) -> list[str | int]:
    """Where variant `index`'s seeds come from: its own, else (a fixed-reward variant) its
    source variant's, else the experiment's."""
    names = [v.name for v in body.variants]
    variant = body.variants[index]
    if variant.seeds is not None:
        return ["body", "variants", index, "seeds"]
    if variant.fixed_reward_of in names:
        return _seeds_field(body, names.index(variant.fixed_reward_of))
    return ["body", "seeds"]


def _relocate(exc: HTTPException, body: ExperimentCreate, index: int, task: str,
              sources: dict[str, list[str | int]]) -> HTTPException:
    """A 422 of `build_specs` for one variant × task, pointed at the experiment's field that
    caused it (`sources`: the experiment's field each config key of the launch came from)."""
    detail = exc.detail[0] if isinstance(exc.detail, list) and exc.detail else {}
    loc = list(detail.get("loc", ["body"]))
    field = loc[1] if len(loc) > 1 else None
    variant = ["body", "variants", index]
    if field == "config":
        key = loc[2] if len(loc) > 2 else None
        new = sources.get(str(key), [*variant, "config", *([key] if key else [])])
    elif field == "seeds":
        new = _seeds_field(body, index)
    elif field in ("preset", "algo"):
        new = [*variant, field]
    elif field == "task":
        new = ["body", "tasks", body.tasks.index(task)]
    elif field == "demos":
        new = ([*variant, "demos"] if body.variants[index].demos is not None else
               ["body", "demos"] + ([task] if isinstance(body.demos, dict) else []))
    elif field is not None:
        new = ["body", *loc[1:]]
    else:
        new = loc
    message = f"variant {body.variants[index].name!r} on {task}: {detail.get('msg', exc.detail)}"
    return invalid(new, message, detail.get("type", "value_error"))


def plan_experiment(body: ExperimentCreate, store: Any, owner: str = "") -> list[PlannedRun]:
    """Every run of the experiment, validated (422s naming the experiment's field): the
    training variants' runs first, seed by seed (a variant's own `seeds` replace the
    experiment's), then the fixed-reward runs source run by source run, each naming its
    source (with its own `seeds`, every one of them on every source run)."""
    from backend.learn.fixed_reward import REWARD_ALGOS

    names = [v.name for v in body.variants]
    for i, name in enumerate(names):
        if name in names[:i]:
            raise invalid(["body", "variants", i, "name"], f"variant name {name!r} is used twice")
    if len(set(body.tasks)) != len(body.tasks):
        raise invalid(["body", "tasks"], f"duplicate tasks in {body.tasks}")
    for task in body.task_config:
        if task not in body.tasks:
            raise invalid(["body", "task_config", task],
                          f"task_config names {task!r}, which is not one of the tasks {body.tasks}")
    if isinstance(body.demos, dict):
        for task in body.tasks:
            if task not in body.demos:
                raise invalid(["body", "demos", task], f"no demo selector for task {task!r}")
    for i in range(len(body.variants)):
        _check_variant(body, i)
    training: list[PlannedRun] = []
    # (run, source variant, source seed, index of the fixed-reward variant)
    fixed: list[tuple[PlannedRun, str, int, int]] = []
    for i, variant in enumerate(body.variants):
        algo = _variant_algo(variant)
        source_seeds: list[int] = []
        if variant.fixed_reward_of is not None:
            if variant.fixed_reward_of not in names:
                raise invalid(["body", "variants", i, "fixed_reward_of"],
                              f"no variant named {variant.fixed_reward_of!r}; variants: "
                              f"{', '.join(names)}")
            source = body.variants[names.index(variant.fixed_reward_of)]
            if source.fixed_reward_of is not None or _variant_algo(source) not in REWARD_ALGOS:
                raise invalid(["body", "variants", i, "fixed_reward_of"],
                              f"variant {source.name!r} learns no reward to train on (an AIRL "
                              "or GAIL variant is needed)")
            if variant.preset is not None or (algo is not None and algo != "npg"):
                raise invalid(["body", "variants", i, "algo"],
                              "a fixed-reward variant trains NPG; give no preset or algo")
            source_seeds = source.seeds or body.seeds
        elif variant.reward_iteration is not None:
            raise invalid(["body", "variants", i, "reward_iteration"],
                          "reward_iteration is for fixed-reward variants (with fixed_reward_of)")
        for task in body.tasks:
            here = ["body", "variants", i]
            if variant.fixed_reward_of is not None:
                config = {**variant.config,
                          "iterations": variant.iterations or FIXED_REWARD_ITERATIONS}
                sources: dict[str, list[str | int]] = {
                    "iterations": [*here, "iterations"],
                    **{k: [*here, "config", k] for k in variant.config}}
                run_body = dict(algo="npg", demos=None)
            else:
                length_key = "epochs" if algo == "bc" else "iterations"
                iterations = variant.iterations or body.iterations
                sources = {}
                config = {}
                if iterations is not None:
                    config[length_key] = iterations
                    sources[length_key] = [*here, "iterations"] if variant.iterations else [
                        "body", "iterations"]
                for layer, where in ((body.config, ["body", "config"]),
                                     (body.task_config.get(task, {}),
                                      ["body", "task_config", task]),
                                     (variant.config, [*here, "config"])):
                    config.update(layer)
                    sources.update({k: [*where, k] for k in layer})
                demos = variant.demos or (body.demos[task] if isinstance(body.demos, dict)
                                          else body.demos)
                run_body = dict(algo=variant.algo, preset=variant.preset, demos=demos)
            # A fixed-reward variant's own seeds are the fresh policy's, each used on every
            # source run; without them each source run gets one run with its own seed.
            seeds = variant.seeds or source_seeds or body.seeds
            launch = RunCreate(task=task, config=config, task_overrides=body.task_overrides,
                               seeds=seeds, name=f"{body.name} · {variant.name}"[:200],
                               backend=body.backend, tags=list(body.tags), **run_body)
            try:
                specs = build_specs(launch, store, owner)
            except HTTPException as exc:
                raise _relocate(exc, body, i, task, sources) from exc
            for spec in specs:
                spec.variant = variant.name
                if variant.fixed_reward_of is None:
                    training.append(PlannedRun(spec))
                    continue
                spec.reward_of = {"iteration": variant.reward_iteration}
                for source_seed in (source_seeds if variant.seeds else [spec.seed]):
                    fixed.append((PlannedRun(copy.deepcopy(spec)), variant.fixed_reward_of,
                                  source_seed, i))
    # Seed-major queue order (seed 0 of every variant and task, then seed 1, ...): the queue
    # runs in id order, so a sweep stopped part-way has compared the variants on the same
    # seeds instead of finishing the first variant and starting none of the others.
    seed_rank = {seed: k for k, seed in enumerate(dict.fromkeys(p.spec.seed for p in training))}
    training.sort(key=lambda p: seed_rank[p.spec.seed])
    index = {(p.spec.variant, p.spec.task, p.spec.seed): k for k, p in enumerate(training)}
    if len(training) + len(fixed) > MAX_EXPERIMENT_RUNS:
        raise invalid(["body", "variants"],
                      f"the experiment would queue {len(training) + len(fixed)} runs; at most "
                      f"{MAX_EXPERIMENT_RUNS} (fewer seeds, variants or tasks)")
    for planned, source, seed, i in fixed:
        _check_reward_iteration(body, i, training[index[(source, planned.spec.task, seed)]].spec)
    # Fixed-reward runs source by source, so each source run's evaluations finish together.
    fixed.sort(key=lambda f: index[(f[1], f[0].spec.task, f[2])])
    linked = [PlannedRun(p.spec, index[(source, p.spec.task, seed)])
              for p, source, seed, _ in fixed]
    return training + linked


def _check_variant(body: ExperimentCreate, i: int) -> None:
    """422s for what one variant says that no run would use or could take: an unknown preset
    or algorithm (named here, before a fixed-reward variant that points at it calls it a
    variant that learns no reward), a thesis value for a task the experiment does not run,
    demos or a config `iterations` on a fixed-reward variant (it trains on its source's
    reward for the variant's own `iterations`)."""
    from backend.learn.configs import ALGORITHMS, PRESETS

    variant, here = body.variants[i], ["body", "variants", i]
    if variant.preset is not None and variant.preset not in PRESETS:
        raise invalid([*here, "preset"], f"unknown preset {variant.preset!r}; expected one of "
                                         f"{', '.join(PRESETS)}")
    if variant.algo is not None and variant.algo not in ALGORITHMS:
        raise invalid([*here, "algo"], f"unknown algorithm {variant.algo!r}; expected one of "
                                       f"{', '.join(ALGORITHMS)}")
    for task in variant.thesis:
        if task not in body.tasks:
            raise invalid([*here, "thesis", task], f"thesis names {task!r}, which is not one "
                                                   f"of the tasks {body.tasks}")
    if variant.fixed_reward_of is not None:
        if variant.demos is not None:
            raise invalid([*here, "demos"], "a fixed-reward variant trains on its source's "
                                            f"learned reward and takes no demos, got "
                                            f"{variant.demos!r}")
        if "iterations" in variant.config:
            raise invalid([*here, "config", "iterations"],
                          "give a fixed-reward variant's NPG iterations as its `iterations`, "
                          f"not in config (got {variant.config['iterations']!r})")


def _check_reward_iteration(body: ExperimentCreate, i: int, source: Any) -> None:
    """422 unless fixed-reward variant `i`'s `reward_iteration` is one the source run will
    keep a reward at (every `checkpoint_every` iterations and its last), so a typo fails at
    launch instead of hours later when the source has finished."""
    wanted = body.variants[i].reward_iteration
    if wanted is None:
        return
    from backend.learn.base import is_checkpoint

    every, last = int(source.config["checkpoint_every"]), int(source.iterations)
    kept = [k for k in range(1, last + 1) if is_checkpoint(k, every, last)]
    if wanted in kept:
        return
    shown = ", ".join(map(str, kept)) if len(kept) <= 6 else (
        f"{', '.join(map(str, kept[:3]))}, ..., {kept[-1]}")
    raise invalid(["body", "variants", i, "reward_iteration"],
                  f"reward_iteration {wanted} is not a checkpoint of variant "
                  f"{body.variants[i].fixed_reward_of!r} on {source.task} ({last} iterations, "
                  f"a learned reward kept every {every} and at the last: {shown})")


def public_experiment(record: ExperimentRecord) -> ExperimentPublic:
    return ExperimentPublic(**record.to_dict())


def launch_experiment(body: ExperimentCreate, store: Any, owner: str, cap: int | None
                      ) -> tuple[ExperimentRecord, list[int]]:
    """Validate and queue the whole experiment in one transaction (nothing on any error)."""
    planned = plan_experiment(body, store, owner)
    if cap is not None:
        check_run_cap(store, owner, len(planned), cap, EXPERIMENT_CAP)
    spec = body.model_dump()
    experiment_id, ids = store.experiments.create(body.name, spec, owner, planned)
    return store.experiments.get(experiment_id), ids


def plan_public(planned: list[PlannedRun], body: ExperimentCreate) -> ExperimentPlan:
    sources = {v.name: v.fixed_reward_of for v in body.variants}
    return ExperimentPlan(count=len(planned), runs=[PlannedRunPublic(
        variant=p.spec.variant, task=p.spec.task, seed=p.spec.seed, algo=p.spec.algo,
        preset=p.spec.preset, iterations=p.spec.iterations,
        fixed_reward_of=sources.get(p.spec.variant),
        reward_source_seed=None if p.reward_source is None else planned[p.reward_source].spec.seed)
        for p in planned])


@router.post("/api/experiments", status_code=status.HTTP_201_CREATED,
             response_model=ExperimentLaunched, operation_id="launch_experiment",
             summary="Launch an experiment (or check it: dry_run)",
             responses={200: {"model": ExperimentPlan,
                              "description": "dry_run: the runs it would queue"}})
def create_experiment(body: ExperimentCreate, store: StoreDep, request: Request,
                      dry_run: Annotated[bool, Query(description="validate and list the runs "
                                                                 "without queuing any")] = False
                      ) -> Any:
    """Every variant on every task with every seed (the experiment's, or the variant's own)
    becomes an ordinary queued run (one group per variant and task; fixed-reward variants'
    runs wait for their source run to finish: one per source run, or with `seeds` each of
    them on every source run), queued seed by seed, so a sweep stopped part-way has every
    variant on its first seeds.
    Everything is validated before anything is queued: a 422 names the experiment's field
    (e.g. `variants.1.config.step_size`) and nothing is stored."""
    owner = getattr(request.state, "principal_name", "")
    cap = request.app.state.settings.max_queued_runs_per_token
    if dry_run:
        planned = plan_experiment(body, store, owner)
        check_run_cap(store, owner, len(planned), cap, EXPERIMENT_CAP)
        return JSONResponse(plan_public(planned, body).model_dump())
    record, ids = launch_experiment(body, store, owner, cap)
    return ExperimentLaunched(**record.to_dict(), run_ids=ids)


@router.get("/api/experiments", response_model=list[ExperimentPublic],
            operation_id="list_experiments", summary="List experiments")
def list_experiments(store: StoreDep, limit: Annotated[int, Query(ge=1, le=1000)] = 200,
                     offset: QueryCount = 0) -> list[ExperimentPublic]:
    """Newest first, with their runs' status counts."""
    return [public_experiment(r) for r in store.experiments.list(limit=limit, offset=offset)]


def shipped_experiments() -> list[ExperimentFile]:
    """The experiment files in the shipped experiments/ folder (thesis chapter 5)."""
    folder = experiments_dir()
    files = []
    for path in sorted(folder.glob("*.json")) if folder.is_dir() else []:
        try:
            spec = strict_loads(path.read_text(encoding="utf-8"))
            if not isinstance(spec, dict):
                raise ValueError(f"a JSON object is needed, got {type(spec).__name__}")
            files.append(ExperimentFile(file=path.name, name=spec.get("name", path.stem),
                                        description=spec.get("description", ""), spec=spec))
        except (OSError, ValueError) as exc:  # bad UTF-8, JSON or fields are ValueErrors too
            log.warning("experiment file %s skipped: %s", path, exc)
    return files


@router.get("/api/experiments/files", response_model=list[ExperimentFile],
            operation_id="list_experiment_files", summary="The shipped experiment files")
def list_experiment_files() -> list[ExperimentFile]:
    """The thesis's experiments (figures 5.3–5.6, 5.9 and Table 5.1) as experiment files,
    ready to launch (`POST /api/experiments` with a file's `spec`)."""
    return shipped_experiments()


@router.get("/api/experiments/{experiment_id}", response_model=ExperimentPublic,
            operation_id="get_experiment", summary="One experiment")
def get_experiment(experiment_id: RowId, store: StoreDep) -> ExperimentPublic:
    """The experiment as launched and its runs' status counts (its runs:
    `GET /api/runs?experiment={id}`)."""
    return public_experiment(store.experiments.get(experiment_id))


@router.get("/api/experiments/{experiment_id}/report", operation_id="get_experiment_report",
            summary="The experiment's report (JSON), its table (CSV) or a shareable HTML file",
            responses={200: {"content": {"application/json": {}, "text/csv": {},
                                         "text/html": {}}}})
def get_experiment_report(experiment_id: RowId, store: StoreDep,
                          format: Literal["json", "csv", "html"] = "json") -> Response:
    """Per variant and task: the runs and their status counts, the curves (success rate and
    true return, mean ± std over the group's runs per iteration, with n), and a table row —
    final success mean ± std and n (finished runs), iterations to 80 % and 90 % success
    (`iters_to_80_median`: the median over the runs that have ended with metrics, a run
    that did not get there counting as later than any that did, so null unless more than
    half did, and a run still under way not counted yet; min and max over the runs that got
    there; `reached_80` = how many of those ended runs did),
    training wall-clock, and for fixed-reward variants Table 5.1's figure
    (`fixed_reward_return_mean`: the mean over the variant's runs, every source run ×
    policy seed, of each run's mean over its iterations of the batch's best true episode
    return; `fixed_reward_n` runs; `fixed_reward_by_source`: that figure per source run, mean
    ± std over its policy seeds, JSON only) beside `thesis_value`, and the other reading of the
    thesis's sentence (`fixed_reward_best_mean_return_mean`: the best per-iteration mean
    true return, averaged over the same runs). Also the
    configuration differences between variants and, for AIRL variants on relocate, one run
    each and the latest iteration at which all have a reward map. `progress` (JSON only): the
    sweep's iterations done of all it will run, its pace (iterations per hour over the newest
    stretch of the last 30 min without a stall), the time left at that pace (`eta_s`) and
    `stalled` when no running run holds a live lease (its worker's heartbeat renews it) and nothing
    was written for 10 min or 5 of the sweep's usual gaps. `format=csv`: the
    table; `format=html`: the shareable report, one self-contained file (table and curves,
    plotly.js inlined: it opens offline, with no server)."""
    from backend.store.report_html import report_html

    report = experiment_report(store, experiment_id)
    if format == "csv":
        return Response(table_csv(report["table"]), media_type="text/csv", headers={
            "Content-Disposition": f'attachment; filename="experiment-{experiment_id}.csv"'})
    if format == "html":
        return Response(report_html(report), media_type="text/html; charset=utf-8", headers={
            "Content-Disposition": f'attachment; filename="experiment-{experiment_id}.html"',
            # A download to open elsewhere: never run as a page of this origin.
            "Content-Security-Policy": "sandbox", "X-Content-Type-Options": "nosniff"})
    return Response(finite_dumps(report), media_type="application/json")

"""``reflex-station experiment PLAN.toml --out DIR``: the paper's protocol as resumable steps.

Steps (each writes ``DIR/steps/<step>.json`` when it is complete; a rerun skips a complete step
whose outputs still validate, and resumes an incomplete one where it stopped):

1. ``collect``   reflex and manual demonstrations (``reflex-station collect``; scene seeds pair).
2. ``label``     the simulated five-annotator panel (or: wait for humans on /label).
3. ``pools``     the measured teacher band; visually screened (N of the manual pool) and
                 contact-screened (top N by CQ-near occupancy under the measured band) selections.
4. ``train``     ACT per variant × seed (``reflex-station train``; ``--resume`` continues a run).
5. ``evaluate``  paired trials per policy × condition × gripper mode (``reflex-station evaluate``),
                 then the same panel labels the rollouts.
6. ``report``    metrics, statistics and ``DIR/report.html``.

Every step runs its work as a child process of the same interpreter, so a crash in one never
corrupts the plan's state: a step's record is written (atomically) only after it succeeded.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

from sqlalchemy import select
from sqlalchemy.orm import Session

from controller.config_loader import to_mapping
from experiment.metrics import (
    PAPER_BAND,
    TeacherBand,
    band_mean_sd,
    band_p10_p90,
    episode_regime,
)
from experiment.plan import Condition, ExperimentPlan, Labeling, Variant
from experiment.report import ReportInput, TrialRecord, write_report
from experiment.rollouts import hold_opening_mm, regime_of_episode, stable_hold_fn_min
from experiment.simulated_panel import PanelErrorModel, adjudicate_ties, label_episodes
from storage.index.db import IndexDB
from storage.index.models import Dataset, Episode, Outcome
from storage.index.schema import open_index
from storage.outcomes import episode_consensus, record_selection
from storage.reader import DatasetReader
from storage.screening import (
    ContactScreening,
    PoolEpisode,
    VisualScreening,
    contact_screening,
    load_pool,
    visual_screening,
)

STEPS = ("collect", "label", "pools", "train", "evaluate", "report")
REFLEX_DATASET = "demos_reflex"
MANUAL_DATASET = "demos_manual"


class ExperimentError(RuntimeError):
    """A step cannot run or failed; the message says which and why."""


Runner = Callable[[Sequence[str], Path], None]


def run_cli(args: Sequence[str], log: Path) -> None:
    """Run ``reflex-station ARGS`` in a child process; its output goes to ``log``."""
    log.parent.mkdir(parents=True, exist_ok=True)
    with log.open("a", encoding="utf-8") as fh:
        fh.write(f"$ reflex-station {' '.join(args)}\n")
        fh.flush()
        proc = subprocess.run([sys.executable, "-m", "server.cli", *args], stdout=fh,
                              stderr=subprocess.STDOUT, env=os.environ.copy(), check=False)
    if proc.returncode != 0:
        tail = log.read_text(encoding="utf-8", errors="replace").strip().splitlines()[-3:]
        raise ExperimentError(f"reflex-station {args[0]} exited {proc.returncode}: {' | '.join(tail)}")


@dataclass
class Experiment:
    plan: ExperimentPlan
    out: Path
    run: Runner = run_cli
    stream: TextIO = field(default_factory=lambda: sys.stdout)
    progress: Path | None = None
    """JSONL file to append one record per finished unit to (``step``/``total_steps``: the jobs
    service's progress format; units are collection per mode, label, pools, each training run, each
    evaluation cell and the report)."""
    _units_done: int = field(default=0, init=False, repr=False)
    _progress_lock: threading.Lock = field(default_factory=threading.Lock, init=False, repr=False)
    _t0: float = field(default_factory=time.monotonic, init=False, repr=False)
    _trial_duration_s: float | None = field(default=None, init=False, repr=False)

    # ----------------------------------------------------------------------------- bookkeeping

    @property
    def data_dir(self) -> Path:
        return self.out / "station"

    @property
    def db_url(self) -> str:
        return f"sqlite:///{self.data_dir / 'index.sqlite'}"

    def _record_path(self, step: str) -> Path:
        return self.out / "steps" / f"{step}.json"

    def record(self, step: str) -> dict[str, Any] | None:
        path = self._record_path(step)
        if not path.is_file():
            return None
        return json.loads(path.read_text(encoding="utf-8"))

    def _save(self, step: str, payload: dict[str, Any]) -> None:
        path = self._record_path(step)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(".json.tmp")
        tmp.write_text(json.dumps(payload, indent=2, sort_keys=True), encoding="utf-8")
        tmp.replace(path)

    def _say(self, text: str) -> None:
        print(text, file=self.stream, flush=True)

    def _log(self, name: str) -> Path:
        return self.out / "logs" / f"{name}.log"

    def total_units(self) -> int:
        p = self.plan
        return 2 + 2 + len(p.train.variants) * len(p.train.seeds) + len(self._cells()) + 1

    def _unit_done(self, stage: str, what: str) -> None:
        with self._progress_lock:
            self._units_done += 1
            if self.progress is None:
                return
            record = {"step": self._units_done, "total_steps": self.total_units(), "stage": stage,
                      "unit": what, "wall_s": round(time.monotonic() - self._t0, 3)}
            self.progress.parent.mkdir(parents=True, exist_ok=True)
            with self.progress.open("a", encoding="utf-8") as fh:
                fh.write(json.dumps(record) + "\n")

    def _threads_args(self) -> list[str]:
        # Side-by-side children each get one torch thread (two threads each would oversubscribe).
        return ["--threads", "1"] if self.plan.workers > 1 else []

    def _in_parallel(self, stage: str, units: Sequence[tuple[str, Callable[[], None]]]) -> None:
        """Run the units ``plan.workers`` at a time; every unit finishes (a failed one does not
        orphan the others' children), then the first failure is raised."""
        errors: list[BaseException] = []

        def one(unit: tuple[str, Callable[[], None]]) -> None:
            name, work = unit
            if errors:  # something failed: start nothing new
                return
            try:
                work()
            except BaseException as exc:  # re-raised below, once the running units have finished
                errors.append(exc)
                return
            self._unit_done(stage, name)

        if self.plan.workers == 1 or len(units) <= 1:
            for unit in units:
                one(unit)
                if errors:
                    break
        else:
            with ThreadPoolExecutor(max_workers=self.plan.workers) as pool:
                list(pool.map(one, units))
        if errors:
            raise errors[0]

    def _db(self) -> IndexDB:
        return open_index(self.db_url)

    # ------------------------------------------------------------------------------------ steps

    def run_all(self, until: str | None = None) -> Path | None:
        self.out.mkdir(parents=True, exist_ok=True)
        (self.out / "plan.json").write_text(json.dumps(_plain(self.plan), indent=2), encoding="utf-8")
        for step in STEPS:
            done = self.record(step)
            if done is not None and getattr(self, f"valid_{step}")(done):
                self._say(f"[{step}] done earlier ({done.get('wall_s', 0):.0f} s), skipped")
                for _ in range(self._step_units(step)):
                    self._unit_done(step, "done earlier")
            else:
                t0 = time.monotonic()
                self._say(f"[{step}] running")
                payload = getattr(self, f"step_{step}")()
                payload["wall_s"] = time.monotonic() - t0
                self._save(step, payload)
                if step in ("label", "pools", "report"):
                    self._unit_done(step, step)
                self._say(f"[{step}] done in {payload['wall_s']:.0f} s")
            if step == until:
                return None
        return self.out / "report.html"

    def _step_units(self, step: str) -> int:
        p = self.plan
        return {"collect": 2, "train": len(p.train.variants) * len(p.train.seeds),
                "evaluate": len(self._cells())}.get(step, 1)

    def _episodes(self, dataset: str) -> int:
        root = self.data_dir / "datasets" / dataset
        if not (root / "meta" / "info.json").is_file():
            return 0
        return len(DatasetReader(root).active_episode_indices())

    # 1. collect
    def step_collect(self) -> dict[str, Any]:
        c = self.plan.collect

        def collect(mode: str, dataset: str, n: int) -> None:
            have = self._episodes(dataset)
            if have < n:  # resume: episode i has seed c.seed + i, so continue at the next seed
                self.run(["collect", "--mode", mode, "--episodes", str(n - have),
                          "--seed", str(c.seed + have), "--object", c.object, "--out", str(self.data_dir),
                          "--dataset", dataset], self._log(f"collect-{mode}"))
            got = self._episodes(dataset)
            if got != n:
                raise ExperimentError(f"collect: {dataset} has {got} episodes, the plan asks for {n}")

        self.data_dir.mkdir(parents=True, exist_ok=True)
        with self._db():  # create and migrate the index once, before two children open it together
            pass
        self._in_parallel("collect", [
            (mode, lambda m=mode, d=dataset, n=n: collect(m, d, n))
            for mode, dataset, n in (("reflex", REFLEX_DATASET, c.reflex_episodes),
                                     ("manual", MANUAL_DATASET, c.manual_episodes))])
        return {"reflex_episodes": c.reflex_episodes, "manual_episodes": c.manual_episodes}

    def valid_collect(self, rec: dict[str, Any]) -> bool:
        return (self._episodes(REFLEX_DATASET) == self.plan.collect.reflex_episodes
                and self._episodes(MANUAL_DATASET) == self.plan.collect.manual_episodes)

    # 2. label
    @staticmethod
    def _dataset_episode_ids(session: Session, dataset: str) -> list[int]:
        return list(session.execute(select(Episode.id).join(Dataset).where(Dataset.name == dataset)
                                    .order_by(Episode.episode_index)).scalars())

    def _panel(self) -> PanelErrorModel:
        lab = self.plan.label
        return PanelErrorModel(p_confuse=lab.p_confuse, p_deformation_flip=lab.p_deformation_flip)

    def _label_datasets(self, datasets: Sequence[str]) -> int:
        with self._db() as db, db.transaction() as s:
            ids = [i for d in datasets for i in self._dataset_episode_ids(s, d)]
            if self.plan.label.panel is Labeling.SIMULATED:
                label_episodes(s, ids, seed=self.plan.label.panel_seed, model=self._panel())
                adjudicate_ties(s, ids)  # a human panel's ties wait for an admin on /admin
            consensus = episode_consensus(s, episode_ids=ids)
            unresolved = [i for i in ids if i not in consensus or not consensus[i].resolved]
        if unresolved:
            raise ExperimentError(f"label: {len(unresolved)} of {len(ids)} episodes have no resolved "
                                  "consensus yet; label them on /label (and adjudicate ties on /admin), "
                                  "then run the experiment again")
        return len(ids)

    def step_label(self) -> dict[str, Any]:
        n = self._label_datasets([REFLEX_DATASET, MANUAL_DATASET])
        return {"episodes": n, "panel": self.plan.label.panel.value, "simulated": self._simulated()}

    def _simulated(self) -> bool:
        return self.plan.label.panel is Labeling.SIMULATED

    def valid_label(self, rec: dict[str, Any]) -> bool:
        return rec.get("episodes") == self.plan.collect.reflex_episodes + self.plan.collect.manual_episodes

    # 3. pools
    def _stable_reflex_episodes(self) -> list[int]:
        with self._db() as db, db.session() as s:
            ids = self._dataset_episode_ids(s, REFLEX_DATASET)
            consensus = episode_consensus(s, episode_ids=ids)
            return [s.get(Episode, i).episode_index for i in ids
                    if i in consensus and consensus[i].label is Outcome.STABLE]

    def step_pools(self) -> dict[str, Any]:
        reflex = DatasetReader(self.data_dir / "datasets" / REFLEX_DATASET)
        stable = self._stable_reflex_episodes()
        hold = stable_hold_fn_min(reflex, stable)
        measured = hold.size >= 2
        source = f"measured on {REFLEX_DATASET}"
        band = band_mean_sd(hold, source) if measured else PAPER_BAND
        p1090 = band_p10_p90(hold, source) if measured else None
        manual = DatasetReader(self.data_dir / "datasets" / MANUAL_DATASET)
        p = self.plan.pools
        with self._db() as db, db.transaction() as s:
            ds_id = s.execute(select(Dataset.id).where(Dataset.name == MANUAL_DATASET)).scalar_one()
            pool = load_pool(s, dataset_id=ds_id)
            visual = visual_screening(pool, VisualScreening(n=p.visual_n, seed=p.selection_seed))
            # Contact screening under the *measured* band: recount N_t per episode from its frames.
            recounted = []
            for e in pool:
                r = regime_of_episode(manual, e.episode_index, band)
                recounted.append(PoolEpisode(e.episode_id, e.dataset_id, e.dataset, e.episode_index,
                                             e.consensus, r.cq_frames, r.cq_near_frames))
            contact = contact_screening(recounted, ContactScreening(n=p.contact_n))
            rule = {**contact.rule, "teacher_band": {"center": band.center, "half_width": band.half_width,
                                                     "source": band.source}}
            visual_row = record_selection(s, visual.kind, visual.rule, visual.source_episode_ids,
                                          visual.selected_episode_ids)
            contact_row = record_selection(s, contact.kind, rule, contact.source_episode_ids,
                                           contact.selected_episode_ids)
            ids = {"visual": visual_row.id, "contact": contact_row.id}
        return {"band": _band_json(band), "band_p10_p90": _band_json(p1090) if p1090 else None,
                "hold_opening_mm": hold_opening_mm(reflex, stable),
                "stable_reflex_episodes": stable, "selections": ids,
                "visual_selected": visual.selected_episode_indices,
                "contact_selected": contact.selected_episode_indices}

    def valid_pools(self, rec: dict[str, Any]) -> bool:
        return bool(rec.get("selections"))

    # 4. train
    def _run_dir(self, variant: Variant, seed: int) -> Path:
        return self.out / "train" / variant.value / f"seed-{seed}"

    def _train_args(self, variant: Variant, seed: int) -> list[str]:
        t = self.plan.train
        pools = self.record("pools") or {}
        args = ["train", "--data-dir", str(self.data_dir), "--preset", t.preset, "--steps", str(t.steps),
                "--batch", str(t.batch), "--seed", str(seed), "--out", str(self._run_dir(variant, seed))]
        if variant in (Variant.REFLEX, Variant.REFLEX_DYN):
            args += ["--dataset", REFLEX_DATASET]
        else:
            kind = "visual" if variant is Variant.VISUAL_MANUAL else "contact"
            args += ["--dataset", MANUAL_DATASET, "--selection", str(pools["selections"][kind])]
        if variant is Variant.REFLEX_DYN:
            args += ["--dyn-loss", str(t.dyn_loss)]
        return args

    def step_train(self) -> dict[str, Any]:
        runs = {}
        units = []
        for variant in self.plan.train.variants:
            for seed in self.plan.train.seeds:
                run_dir = self._run_dir(variant, seed)
                runs[f"{variant.value}/{seed}"] = str(run_dir)
                units.append((f"{variant.value}/{seed}", lambda v=variant, s=seed: self._train_one(v, s)))
        self._in_parallel("train", units)
        return {"runs": runs}

    def _train_one(self, variant: Variant, seed: int) -> None:
        run_dir = self._run_dir(variant, seed)
        if (run_dir / "summary.json").is_file():
            return
        args = self._train_args(variant, seed) + self._threads_args()
        if (run_dir / "checkpoints" / "latest").is_file():
            args.append("--resume")
        self._say(f"  train {variant.value} seed {seed}")
        self.run(args, self._log(f"train-{variant.value}-{seed}"))

    def valid_train(self, rec: dict[str, Any]) -> bool:
        return all((self._run_dir(v, s) / "summary.json").is_file()
                   for v in self.plan.train.variants for s in self.plan.train.seeds)

    # 5. evaluate
    def _cells(self) -> list[tuple[Variant, int, Condition, bool]]:
        e = self.plan.evaluate
        return [(v, s, c, a) for v in self.plan.train.variants for s in self.plan.train.seeds
                for c in e.conditions for a in e.arbiter]

    @staticmethod
    def _eval_dataset(variant: Variant, seed: int, condition: Condition, arbiter: bool) -> str:
        return f"eval_{variant.value}_s{seed}_{condition.value}_{'arb' if arbiter else 'po'}"

    def step_evaluate(self) -> dict[str, Any]:
        e = self.plan.evaluate
        names = [self._eval_dataset(*cell) for cell in self._cells()]

        def cell_run(variant: Variant, seed: int, condition: Condition, arbiter: bool) -> None:
            name = self._eval_dataset(variant, seed, condition, arbiter)
            have = self._episodes(name)
            settings = self._cell_settings(variant, seed, condition, arbiter)
            recorded = self._recorded_settings(name)
            changed = _changed_keys(recorded, settings)
            if have > 0 and changed:
                raise ExperimentError(
                    f"evaluate: {name} holds {have} trials recorded with other settings (changed: "
                    f"{', '.join(changed)}); move its dataset aside or run with a fresh --out")
            if have >= e.trials:
                return
            if have == 0 or recorded is None:
                path = self._settings_path(name)
                path.parent.mkdir(parents=True, exist_ok=True)
                path.write_text(json.dumps(settings, indent=2, sort_keys=True), encoding="utf-8")
            # Resume an interrupted cell: trial i always has scene seed e.seed + i (paired rows).
            self._say(f"  evaluate {name}")
            self.run(["evaluate", "--checkpoint", str(self._run_dir(variant, seed)),
                      "--trials", str(e.trials - have), "--condition", condition.value,
                      "--arbiter", "on" if arbiter else "off", "--seed", str(e.seed + have),
                      "--schedule", e.schedule, "--duration-s", f"{self.trial_duration_s():.1f}",
                      *self._arbiter_thresholds(), *self._threads_args(),
                      "--out", str(self.data_dir), "--dataset", name,
                      # each cell its own trials.csv / summary.json (cells run side by side)
                      "--report", str(self.out / "evaluate" / name)],
                     self._log(f"evaluate-{name}"))

        self._in_parallel("evaluate", [(self._eval_dataset(*cell), lambda c=cell: cell_run(*c))
                                       for cell in self._cells()])
        self._label_datasets(names)
        return {"datasets": names}

    def _settings_path(self, name: str) -> Path:
        return self.out / "evaluate" / name / "settings.json"

    def _recorded_settings(self, name: str) -> dict[str, Any] | None:
        path = self._settings_path(name)
        if not path.is_file():  # a cell from before settings were recorded: taken as it is
            return None
        return json.loads(path.read_text(encoding="utf-8"))

    def _cell_settings(self, variant: Variant, seed: int, condition: Condition,
                       arbiter: bool) -> dict[str, Any]:
        """What a cell's trials depend on besides the code: the policy (its run's summary), the
        condition, the gripper mode, the scene seeds, the schedule, the trial length and the
        arbiter's thresholds. A resumed cell must have been recorded with the same."""
        e = self.plan.evaluate
        summary = self._run_dir(variant, seed) / "summary.json"
        return {"checkpoint": str(self._run_dir(variant, seed)),
                "checkpoint_summary": summary.read_text(encoding="utf-8") if summary.is_file() else None,
                "condition": condition.value, "arbiter": arbiter, "seed": e.seed,
                "schedule": e.schedule, "duration_s": round(self.trial_duration_s(), 1),
                "thresholds": self._arbiter_thresholds() if arbiter else []}

    def trial_duration_s(self) -> float:
        """The plan's trial length, or ``duration_factor`` x the longest collected demonstration
        (rounded up to 0.1 s, so the recorded settings match on a resume)."""
        e = self.plan.evaluate
        if e.duration_s is not None:
            return e.duration_s
        if self._trial_duration_s is None:
            self._trial_duration_s = self._demo_sized_duration_s(e.duration_factor)
        return self._trial_duration_s

    def _demo_sized_duration_s(self, factor: float) -> float:
        longest_s = 0.0
        for name in (REFLEX_DATASET, MANUAL_DATASET):
            root = self.data_dir / "datasets" / name
            if (root / "meta" / "info.json").is_file():
                longest_s = max([longest_s, *(ep.duration_s for ep in DatasetReader(root).episodes(False))])
        if longest_s <= 0.0:
            raise ExperimentError("evaluate: no collected demonstration to size the trials by; "
                                  "set evaluate.duration_s in the plan")
        return math.ceil(10.0 * factor * longest_s - 1e-9) / 10.0

    def _arbiter_thresholds(self) -> list[str]:
        hold = (self.record("pools") or {}).get("hold_opening_mm")
        if hold is None:  # no stable reflex hold measured: the controller's own defaults
            return []
        e = self.plan.evaluate
        return ["--g-close-mm", f"{hold + e.g_close_margin_mm:.2f}",
                "--g-open-mm", f"{hold + e.g_open_margin_mm:.2f}"]

    def valid_evaluate(self, rec: dict[str, Any]) -> bool:
        # Complete, and recorded with today's settings (a changed plan reruns the step, which then
        # refuses the stale cells with a clear error instead of reporting them).
        if any(_changed_keys(self._recorded_settings(self._eval_dataset(*cell)), self._cell_settings(*cell))
               for cell in self._cells()):
            return False
        # Every cell of today's plan, not only those the record lists: a plan that gained a
        # condition, a gripper mode, a variant or a seed must evaluate the new cells.
        names = [self._eval_dataset(*cell) for cell in self._cells()]
        return all(self._episodes(n) >= self.plan.evaluate.trials for n in names)

    # 6. report
    def step_report(self) -> dict[str, Any]:
        pools = self.record("pools") or {}
        band = _band_from(pools.get("band")) or PAPER_BAND
        p1090 = _band_from(pools.get("band_p10_p90"))
        trials: list[TrialRecord] = []
        source = "simulated panel" if self._simulated() else "human consensus"
        with self._db() as db, db.session() as s:
            for variant, seed, condition, arbiter in self._cells():
                name = self._eval_dataset(variant, seed, condition, arbiter)
                reader = DatasetReader(self.data_dir / "datasets" / name)
                ids = self._dataset_episode_ids(s, name)
                consensus = episode_consensus(s, episode_ids=ids)
                for episode_id in ids:
                    ep = s.get(Episode, episode_id)
                    frames = reader.frames(ep.episode_index)
                    regime = episode_regime(frames["tactile.fn_min"], frames["timestamp"], band,
                                            gripper_mm=frames["observation.state"][:, 6])
                    info = reader.episode(ep.episode_index)
                    video = info.videos.get("observation.images.front")
                    link = ""
                    if video is not None:
                        rel = os.path.relpath(video.path, self.out)
                        link = f"{rel}#t={video.from_s:.2f},{video.to_s:.2f}"
                    label = consensus[episode_id].label
                    trials.append(TrialRecord(
                        variant.value, seed, condition.value, arbiter, ep.episode_index,
                        int(ep.seed if ep.seed is not None else -1),
                        label.value if label is not None else "loose", source, regime, video=link,
                        trace_t_s=tuple(float(x) for x in frames["timestamp"][::3]),
                        trace_fn_min=tuple(float(x) for x in frames["tactile.fn_min"][::3])))
        with (self.out / "trials.jsonl").open("w", encoding="utf-8") as fh:
            for t in trials:
                fh.write(t.to_json() + "\n")
        walls = {step: (self.record(step) or {}).get("wall_s", 0.0) for step in STEPS[:-1]}
        data = ReportInput(self.plan.name, tuple(trials), band, p1090, simulator=_simulator_params(),
                           sensitivity_note=_sensitivity_text(),
                           labels_simulated=self._simulated(), step_wall_s=walls,
                           main_seed=self.plan.train.seeds[0], evaluation=self._evaluation_settings())
        path = write_report(data, self.out)
        return {"report": str(path), "trials": len(trials)}

    def _evaluation_settings(self) -> dict[str, Any]:
        e = self.plan.evaluate
        rule = ("plan" if e.duration_s is not None
                else f"{e.duration_factor:g} x the longest collected demonstration")
        try:
            duration: float | str = self.trial_duration_s()
        except ExperimentError as exc:
            duration = str(exc)
        return {"trial_duration_s": duration, "trial_duration_rule": rule, "schedule": e.schedule,
                "trials_per_cell": e.trials, "first_scene_seed": e.seed,
                "arbiter_thresholds": self._arbiter_thresholds() or "controller defaults"}

    def valid_report(self, rec: dict[str, Any]) -> bool:
        return False  # always rebuilt: cheap, and it must reflect the latest labels


def _changed_keys(recorded: dict[str, Any] | None, settings: dict[str, Any]) -> list[str]:
    """The settings a cell was recorded with that differ from ``settings`` (none when not recorded)."""
    if recorded is None:
        return []
    return sorted(k for k in settings.keys() | recorded.keys() if settings.get(k) != recorded.get(k))


def _band_json(band: TeacherBand) -> dict[str, Any]:
    return {"center": band.center, "half_width": band.half_width, "source": band.source,
            "frames": band.frames}


def _band_from(data: dict[str, Any] | None) -> TeacherBand | None:
    return TeacherBand(**data) if data else None


SIMULATION_DOC = Path(__file__).resolve().parent.parent / "docs" / "simulation.md"


def _sensitivity_text(doc: Path = SIMULATION_DOC) -> str:
    """The simulator issue's published sensitivity results (``docs/simulation.md``, "Sensitivity"),
    quoted into the report so it states them beside the run's figures."""
    where = "benchmarks/sim_sensitivity.py; docs/simulation.md, section Sensitivity"
    try:
        text = doc.read_text(encoding="utf-8")
    except OSError:
        return f"Simulator sensitivity: {where} (not found beside this installation)."
    start = text.find("#### Sensitivity")
    if start < 0:
        return f"Simulator sensitivity: {where} (no such section found)."
    end = text.find("\n#", start + 1)
    return f"Simulator sensitivity ({where}):\n\n" + text[start + len("#### Sensitivity"):
                                                             end if end > 0 else None].strip()


def _simulator_params() -> dict[str, Any]:
    from controller.sim.episode import EpisodeConfig  # the simulator is imported only for the report

    return to_mapping(EpisodeConfig())


def _plain(plan: ExperimentPlan) -> dict[str, Any]:
    return to_mapping(plan)

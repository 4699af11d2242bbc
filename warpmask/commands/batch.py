"""Many-face batch design (``warpmask batch``): one template, many faces, designed together.

A design batch has ``batch_size`` slots (:mod:`warpmask.commands.design_slots`): a face whose
design stops leaves its slot and is written at once; once ``refill`` slots are free the next
faces are set up and join the designs still going, so no face waits for the slowest.  The next
faces are set up ahead, in ``setup_workers`` processes of their own (:class:`_SetUpAhead`), while
the slots design, and a writer thread (:class:`_Writer`) writes each finished face's files: what
they need from the device is read on the main thread first, since Warp's tape and graph capture
are process-wide and a thread's launches could land on a design step's tape.  An evaluation
batch (``evaluate_only``) solves ``batch_size`` faces at a time, each set up in turn.

Faces come from mesh files or folders, or are drawn from a linear morphable face model
(:func:`sampled_faces`).  Each face gets a folder ``OUT/faces/NAME/`` with the outputs of
``warpmask design`` (or, with ``evaluate_only``, of ``warpmask fit``) and, written last and
atomically, ``result.json``: the face's status (``done`` or ``failed``, with the error and the
stage it failed at), its initial and optimised measures, its time and ``face_notes`` (how the
scan was read where not as given: scaled, turned, smoothed, landmarks read again).  A face with a
``result.json`` is finished: running the same batch again skips it (``retry_failed`` runs the
failed ones again), so an interrupted batch resumes and never loses a finished face.

Before the shapes are designed together, each face's template size and rigid placement are
chosen on its own (:func:`~warpmask.commands.design.place_for_batch`, the scene tables'
``[placement]``, on by default; ``place`` / ``--no-place`` turn it off), and ``result.json``
records the choice (``placement``).

Failures stay with their face: a mesh that cannot be read, landmarks or a template that cannot
be placed, a placement search that cannot start, a cushion that cannot be meshed (its shell
folds), or an initial design that cannot be evaluated (no contact, no convergence) is recorded
with the stage it failed at and the batch goes on without it (an initial design placed through
landmarks read from the scan is first placed again through the scene's ``[landmarks] model``
where it names one); an error inside a batch's optimisation reruns that batch's faces one at a
time, so only the face that causes it fails.

``OUT/summary.{csv,json,md}``: one row per face of the run (units: mm, N, MPa), rewritten
after every refill (evaluation: every batch).  A design's time per face is its share of the
rounds it took part in (each round's wall time over the designs going in it) and of the set-up
of every batch map it was in; an evaluation's is the batch's wall time over its size.  The
set-up of each face (loading, landmarks, template placement, the size and placement search) is
timed on its own.
"""

from __future__ import annotations

import csv
import io
import json
import re
import sys
import time
import traceback
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import trimesh
import warp as wp

from warpmask.commands.choose_placement import PlacementChoice, placement_for
from warpmask.commands.console import init_warp
from warpmask.commands.design import design_outputs, place_for_batch, run_design_batch
from warpmask.commands.design_slots import DesignSlots
from warpmask.commands.fit import FitResult, solver_settings, write_fit
from warpmask.commands.placement import SceneSetup, missing_skin_note, place_scene, placed_through_model, with_model
from warpmask.design.map import DesignError
from warpmask.design.settings import design_settings
from warpmask.face.expressions import ExpressionSampler, expression_weights
from warpmask.face.mesh import SUPPORTED_SUFFIXES
from warpmask.face.model_fit import load_face_model
from warpmask.geometry.tetmesh import ShellGeometryError
from warpmask.io.export import atomic_write
from warpmask.io.scene import scene_from_mapping
from warpmask.sim.measures import compute_measures
from warpmask.sim.model import ModelBuilder
from warpmask.sim.solver import SolverQuasiStatic, SolveStatus

RESULT_FILE = "result.json"


class BatchError(ValueError):
    """A batch cannot start (no faces, a bad face model file, clashing names)."""


@dataclass(kw_only=True)
class FaceJob:
    """One face of a batch: ``name`` (its folder), the mesh file, landmarks given [mm]."""

    name: str
    path: Path
    landmarks: dict = field(default_factory=dict)
    source: str = ""


@dataclass(kw_only=True, frozen=True)
class BatchSettings:
    """``tables``: scene tables every face shares (discretisation, material, alignment, solver,
    design, ...), as in a scene file; ``template``: the cushion template placed on each face."""

    template: str = "full-face"
    batch_size: int = 16
    evaluate_only: bool = False
    retry_failed: bool = False
    tables: dict = field(default_factory=dict)
    steps: int | None = None
    place: bool | None = None  # the size and placement search before a design: None, the tables' [placement] (on)
    refill: int | None = None  # free slots that let the next faces in (None: a quarter of batch_size, at least 1)
    setup_workers: int = 1  # processes that set the next faces up while the slots design (0: none, in turn)
    formats: tuple = (
        "stl",
    )  # of each optimised cushion's surface and shell; () writes none (the shell is still checked)


def face_jobs(paths: list) -> list:
    """Jobs from mesh files and folders (their ``*.ply``, ``*.obj``, ``*.stl``, sorted)."""
    files = []
    for p in map(Path, paths):
        if p.is_dir():
            files += sorted(f for f in p.iterdir() if f.suffix.lower() in SUPPORTED_SUFFIXES)
        elif p.exists():
            files.append(p)
        else:
            raise BatchError(f"{p}: no such face file or folder")
    if not files:
        raise BatchError(f"no face meshes ({', '.join(SUPPORTED_SUFFIXES)}) in {', '.join(map(str, paths))}")
    jobs, seen = [], {}
    for f in files:
        name = _safe(f.stem)
        if name in seen:
            name = _safe(f"{f.parent.name}_{f.stem}")
        if name in seen:
            raise BatchError(f"{f} and {seen[name]} would share the output folder {name}: rename one")
        seen[name] = f
        jobs.append(FaceJob(name=name, path=f, source=str(f)))
    return jobs


def _safe(name: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", name).strip("._") or "face"


def sampled_faces(
    model_file: Path,
    count: int,
    *,
    seed: int,
    out: Path,
    sigma: float = 1.0,
    expressions: Path | None = None,
    expression_scale: float = 0.0,
    expression_sampler: ExpressionSampler = ExpressionSampler.GROUPS,
) -> list:
    """Draw ``count`` faces from a linear face model and write each as ``OUT/faces/NAME/face.ply``.

    The model file (``.npz``, mm) is laid out as :mod:`warpmask.face.model_fit` says (that of the
    ICT-FaceKit model).
    Identity weights are N(0, ``sigma``^2); with ``expressions`` (a file holding
    ``expression_basis`` (E, V, 3) and ``expression_names`` (E,)) and ``expression_scale`` > 0,
    expression weights are drawn by ``expression_sampler`` with intensities up to
    ``expression_scale`` (:func:`warpmask.face.expressions.expression_weights`; the groups a face
    shows are in its job's ``source``).  Each face is moved so that its nose tip is at the origin.  The
    same ``seed`` gives the same faces (face k uses ``default_rng([seed, k])``, so a larger
    ``count`` keeps the first faces).  The landmarks come from the model's vertices
    (:func:`warpmask.face.model_fit.load_face_model`), so that no sample depends on detecting them."""
    model_file = Path(model_file)
    use_expressions = expressions is not None and expression_scale > 0.0
    model = load_face_model(model_file, expressions if use_expressions else None)
    index = model.landmark_vertices
    jobs = []
    for k in range(count):
        rng = np.random.default_rng([seed, k])
        weights = np.zeros(len(model.basis))
        weights[: model.identity_count] = sigma * rng.standard_normal(model.identity_count)
        source = f"{model_file.name} seed {seed} sample {k}"
        if use_expressions:
            ew, shown = expression_weights(model.expression_names, expression_sampler, expression_scale, rng)
            weights[model.identity_count :] = ew
            shows = "every shape" if expression_sampler is ExpressionSampler.EVERY else ", ".join(shown) or "neutral"
            source += f" (expressions: {shows})"
        vertices = model.vertices(weights)
        vertices -= vertices[index["nose_tip"]]
        vertices = vertices.astype(np.float32).astype(
            np.float64
        )  # what the PLY file holds: the landmarks agree with it
        name = f"sample_{seed}_{k:05d}"
        path = Path(out) / "faces" / name / "face.ply"
        if not path.exists():
            atomic_write(
                path, lambda tmp: trimesh.Trimesh(vertices, model.triangles, process=False).export(tmp, file_type="ply")
            )
        jobs.append(
            FaceJob(
                name=name,
                path=path,
                landmarks={k2: vertices[i].tolist() for k2, i in index.items()},
                source=source,
            )
        )
    return jobs


# -- running -------------------------------------------------------------------------------------
@dataclass(kw_only=True)
class _Ready:
    job: FaceJob
    setup: SceneSetup  # model filled in per batch
    setup_seconds: float  # loading, landmarks, placement and the size and placement search [s]
    placement: PlacementChoice | None = None  # the size and placement chosen before the design


def run_batch(
    jobs: list, out: Path, settings: BatchSettings, *, device=None, progress=None, summary: bool = True
) -> list:
    """Design (or evaluate) every face of ``jobs``; returns the summary rows (one per job).
    Without ``summary`` no ``summary.*`` is written (a shard of a larger run, whose driver
    writes it) and the rows are not read."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    todo = [j for j in jobs if not _finished(out, j, settings.retry_failed)]
    if progress:
        progress.start(len(jobs), len(jobs) - len(todo))
    after = (lambda: write_summary(out, jobs)) if summary else (lambda: None)
    if settings.evaluate_only:
        for start in range(0, len(todo), settings.batch_size):
            chunk = todo[start : start + settings.batch_size]
            ready = [r for r in (_prepare(out, j, settings, device, progress) for j in chunk) if r is not None]
            _run_isolated(out, ready, settings, device, progress)
            after()
    else:
        _design_in_slots(out, todo, settings, device, progress, after)
    rows = write_summary(out, jobs) if summary else []
    if progress:
        progress.close()
    return rows


def result_status(out: Path, job: FaceJob) -> str | None:
    """The status of the face's ``result.json`` (done, failed), or None where it has none (or
    one that cannot be read: that is not finished work)."""
    path = out / "faces" / job.name / RESULT_FILE
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text()).get("status")
    except (OSError, json.JSONDecodeError):
        return None


def _finished(out: Path, job: FaceJob, retry_failed: bool) -> bool:
    status = result_status(out, job)
    return status is not None and not (retry_failed and status == "failed")


def _scene_of(job: FaceJob, settings: BatchSettings):
    data = {k: dict(v) for k, v in settings.tables.items()}
    data["scene"] = {"name": job.name}
    face = dict(data.get("face", {}))
    face.pop("headform", None)
    face["path"] = str(job.path)
    data["face"] = face
    if job.landmarks:
        data["landmarks"] = dict(job.landmarks)
    data["cushion"] = {**data.get("cushion", {}), "template": settings.template}
    if settings.steps is not None:
        data["design"] = {**data.get("design", {}), "steps": settings.steps}
    return scene_from_mapping(data)


@dataclass(kw_only=True, frozen=True)
class _Failure:
    """Why a face could not be set up (picklable: it may come from a set-up process)."""

    stage: str
    error: str
    traceback: str

    @classmethod
    def of(cls, stage: str, exc: BaseException) -> "_Failure":
        message = str(exc) or type(exc).__name__
        return cls(
            stage=stage,
            error=f"{type(exc).__name__}: {message}",
            traceback="".join(traceback.format_exception_only(type(exc), exc)).strip(),
        )


def _set_up(job: FaceJob, settings: BatchSettings, device) -> _Ready | _Failure:
    """A face's set-up: its scene, placed cushion and (design batches) size and placement; it
    writes nothing, so a set-up process can run it (:class:`_SetUpAhead`)."""
    start = time.perf_counter()
    try:
        scene = _scene_of(job, settings)
        placed = place_scene(scene, device=device)
    except Exception as exc:  # noqa: BLE001 - every failure of one face is that face's record
        return _Failure.of("setup", exc)
    setup = SceneSetup(
        scene=scene,
        face=placed.face,
        landmarks=placed.landmarks,
        design=placed.design,
        model=None,
        faces=[placed.face],
        landmark_source=placed.landmark_source,
    )
    placement = None if settings.evaluate_only else placement_for(scene, settings.place)
    choice = None
    if placement is not None:
        # Each face's size and placement on its own model, before the batch designs the shapes.
        try:
            chosen, choice = place_for_batch(
                with_model(setup, device), design_settings(scene.design), solver_settings(scene.solver), placement
            )
        except Exception as exc:  # noqa: BLE001 - every failure of one face is that face's record
            return _Failure.of("placement", exc)
        setup = replace(chosen, model=None)
    return _Ready(job=job, setup=setup, setup_seconds=time.perf_counter() - start, placement=choice)


def _prepare(out: Path, job: FaceJob, settings: BatchSettings, device, progress) -> _Ready | None:
    """:func:`_set_up` in this process; a face that fails is recorded (None)."""
    return _recorded(out, job, _set_up(job, settings, device), progress)


def _recorded(out: Path, job: FaceJob, outcome, progress) -> _Ready | None:
    if isinstance(outcome, _Failure):
        _write_failure(out, job, outcome, progress)
        return None
    return outcome


class _SetUpAhead:
    """The faces of ``jobs`` set up in order, ``workers`` processes running ahead of the slots
    (``workers`` 0: each in this process when it is taken).  A set-up process uses a core (or
    the device) the batch's design loop leaves idle; the set-up holds no device arrays, so its
    result crosses processes as it is."""

    def __init__(self, out: Path, jobs: list, settings: BatchSettings, device, progress, workers: int):
        self.out, self.jobs, self.settings, self.device, self.progress = out, list(jobs), settings, device, progress
        self.pool = None
        self.pending = []  # (job, future), in the order of jobs
        if workers > 0 and len(self.jobs) > 1:
            import concurrent.futures
            import multiprocessing

            self.pool = concurrent.futures.ProcessPoolExecutor(
                workers, mp_context=multiprocessing.get_context("spawn"), initializer=init_warp
            )
            self.ahead = workers + settings.batch_size

    @property
    def remaining(self) -> int:
        return len(self.jobs) + len(self.pending)

    def take(self) -> _Ready | None:
        """The next face's set-up (None: it failed, and is recorded)."""
        if self.pool is None:
            return _prepare(self.out, self.jobs.pop(0), self.settings, self.device, self.progress)
        while self.jobs and len(self.pending) < self.ahead:
            job = self.jobs.pop(0)
            self.pending.append((job, self.pool.submit(_set_up, job, self.settings, self.device)))
        job, future = self.pending.pop(0)
        try:
            outcome = future.result()
        except Exception as exc:  # noqa: BLE001 - a set-up process that died fails its face alone
            outcome = _Failure.of("setup", exc)
        return _recorded(self.out, job, outcome, self.progress)

    def close(self) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)


def _design_in_slots(out: Path, todo: list, settings: BatchSettings, device, progress, after) -> None:
    """Design the faces of ``todo`` in ``batch_size`` slots (:mod:`warpmask.commands.design_slots`):
    each face is set up as a slot is about to take it, and written as soon as its design stops;
    ``after()`` runs after every refill's results are written (the summary).  Each face's files
    are written by a writer thread (:class:`_Writer`) while the next designs go on."""
    queue = _SetUpAhead(out, todo, settings, device, progress, settings.setup_workers)
    writer = _Writer()
    try:
        _fill_slots(out, queue, writer, settings, device, progress, after)
    finally:
        writer.close()
        queue.close()


class _Writer:
    """One thread that writes each finished face's files, its ``result.json`` last, and the
    summary, in the order given, while the slots design on: the files are host work only
    (:class:`~warpmask.commands.design.DesignOutputs`).  :meth:`close` waits for all of it (a
    stopped batch loses no finished face) and raises the first error that escaped a task."""

    def __init__(self):
        import concurrent.futures

        self.pool = concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="warpmask-writer")
        self.futures = []

    def submit(self, task) -> None:
        self.futures = [f for f in self.futures if not f.done() or f.exception() is not None]
        self.futures.append(self.pool.submit(task))

    def close(self) -> None:
        self.pool.shutdown(wait=True)
        for f in self.futures:
            f.result()


def _fill_slots(out: Path, queue: _SetUpAhead, writer: _Writer, settings: BatchSettings, device, progress, after):
    slots, began = None, time.perf_counter()
    while True:
        new = []
        while queue.remaining and (slots is None or len(new) < slots.free):
            ready = queue.take()
            if ready is not None:
                new.append(ready)
            if slots is None and ready is not None:
                slots = _slots_for(ready, settings, progress)
        if slots is None:
            return  # no face could be set up
        if new:
            _admit(out, slots, new, settings, device, progress)
        if not slots.slots:
            if queue.remaining:
                continue
            return
        refill = max(1, settings.refill or settings.batch_size // 4) if queue.remaining else None
        going = slots.tags
        try:
            finished = slots.run(refill=refill)
        except Exception as exc:  # noqa: BLE001 - the faces of a failing batch run one at a time
            _one_at_a_time(out, going, exc, settings, device, progress)
            slots.clear()
            writer.submit(after)
            continue
        # size: the slots; wall_s: since the first face's set-up; maps: built so far (one per refill);
        # carried: designs carried from a map into the next.
        info = {
            "size": slots.size,
            "wall_s": time.perf_counter() - began,
            "maps": slots.maps,
            "carried": slots.carried,
            "device": str(slots.map.model.device),
        }
        if slots.map.model.device.is_cuda:
            info["mempool_peak_GiB"] = wp.get_mempool_used_mem_high(slots.map.model.device) / 2**30
        for ready, result in finished:
            _write(out, ready, result, info, settings, progress, per_face=result.seconds, writer=writer)
        writer.submit(after)


def _slots_for(ready: _Ready, settings: BatchSettings, progress):
    """The batch's slots, with the settings of the first face's scene (the tables every face shares)."""
    scene = ready.setup.scene
    design = design_settings(scene.design)
    on_step = (lambda setup, record: progress.step(record.step, design.optimiser.max_steps)) if progress else None
    return DesignSlots(settings.batch_size, design, solver_settings(scene.solver), on_step=on_step)


def _admit(out: Path, slots: DesignSlots, new: list, settings: BatchSettings, device, progress) -> None:
    """Let the faces of ``new`` (_Ready) join the slots; a face whose cushion cannot be meshed or
    whose design cannot start is placed again through the scene's face model where it names one,
    else recorded as failed; where the new batch map cannot be built for another reason, the new
    faces are designed one at a time instead (the faces in the slots go on in every case)."""
    going = slots.tags
    while new:
        try:
            model = _model(going + new, device)
            slots.admit(model, [r.setup for r in new], new)
            return
        except _MeshError as exc:
            if all(k >= len(going) for k in exc.failed):
                for k, error in exc.failed.items():
                    _fail(out, (going + new)[k].job, "mesh", error, progress)
                new = [r for k, r in enumerate(new) if len(going) + k not in exc.failed]
                continue
            error = exc
        except DesignError as exc:
            if exc.invalid and all(k >= len(going) for k in exc.invalid):
                invalid = {k - len(going): reason for k, reason in exc.invalid.items()}
                again = {
                    k: _placed_again(out, new[k], len(going) + k, reason, device, progress)
                    for k, reason in invalid.items()
                }
                new = [again.get(k, r) for k, r in enumerate(new) if again.get(k, r) is not None]
                continue
            error = exc
        except Exception as exc:  # noqa: BLE001 - the new faces are designed alone; the slots go on
            error = exc
        if going or len(new) > 1:
            _one_at_a_time(out, new, error, settings, device, progress)
        else:
            _fail(out, new[0].job, "design", error, progress)
        return


def _run_isolated(out: Path, ready: list, settings: BatchSettings, device, progress) -> None:
    """Run a batch; faces whose shell cannot be meshed or whose design cannot start are recorded
    and the rest rerun; any other error reruns the faces one at a time."""
    while ready:
        try:
            _run(out, ready, settings, device, progress)
            return
        except _MeshError as exc:
            for k, error in exc.failed.items():
                _fail(out, ready[k].job, "mesh", error, progress)
            ready = [r for k, r in enumerate(ready) if k not in exc.failed]
        except DesignError as exc:
            if not exc.invalid:
                raise
            again = {k: _placed_again(out, ready[k], k, reason, device, progress) for k, reason in exc.invalid.items()}
            ready = [again.get(k, r) for k, r in enumerate(ready) if again.get(k, r) is not None]
        except Exception as exc:  # noqa: BLE001
            if len(ready) == 1:
                _fail(out, ready[0].job, "design" if not settings.evaluate_only else "evaluation", exc, progress)
                return
            _one_at_a_time(out, ready, exc, settings, device, progress)
            return


def _one_at_a_time(out: Path, ready: list, exc: BaseException, settings: BatchSettings, device, progress) -> None:
    """The faces of a batch that failed with ``exc``, each run again alone (only the face that
    causes it fails)."""
    print(
        f"warpmask: a batch of {len(ready)} faces failed ({type(exc).__name__}: {exc}); running them one at a time",
        file=sys.stderr,
    )
    for r in ready:
        _run_isolated(out, [r], settings, device, progress)


def _placed_again(out: Path, ready: _Ready, design: int, reason: str, device, progress) -> _Ready | None:
    """A face whose initial design cannot start (``reason``), placed through the scene's face
    model where it names one (as run_design does); else recorded as failed (None).  ``design``:
    its index in the batch model."""
    setup = placed_through_model(ready.setup, reason, device=device)
    if setup is not None:
        return replace(ready, setup=setup)
    model = ready.setup.model  # the batch's
    note = None if model is None else missing_skin_note(ready.setup.face, model.rest_numpy(design))
    _fail(out, ready.job, "initial evaluation", DesignError(reason if note is None else f"{reason}; {note}"), progress)
    return None


class _MeshError(Exception):
    """Faces of a batch whose cushion cannot be meshed: {index in the batch: error}."""

    def __init__(self, failed: dict):
        super().__init__(f"{len(failed)} cushions cannot be meshed")
        self.failed = failed


def _model(ready: list, device):
    """The batch model; where it cannot be built, the faces that cannot alone (a shell that
    folds, an inverted tet) are named in a :class:`_MeshError`."""

    def build(items):
        scene = items[0].setup.scene
        builder = ModelBuilder()
        for r in items:
            builder.add_cushion(r.setup.design, builder.add_face(r.setup.face))
        return builder.finalize(resolution=scene.resolution, material=scene.material, device=device)

    try:
        model = build(ready)
    except ShellGeometryError:
        failed = {}
        for k, r in enumerate(ready):
            try:
                build([r])
            except ShellGeometryError as exc:
                failed[k] = exc
        if not failed:
            raise
        raise _MeshError(failed) from None
    for r in ready:
        r.setup.model = model
    return model


def _run(out: Path, ready: list, settings: BatchSettings, device, progress) -> None:
    start = time.perf_counter()
    model = _model(ready, device)
    scene = ready[0].setup.scene
    solver = solver_settings(scene.solver)
    batch_info = {"size": len(ready), "device": str(model.device)}
    if settings.evaluate_only:
        results = _evaluate(model, ready, solver)
    else:
        design = design_settings(scene.design)
        on_step = (lambda k, record: progress.step(record.step, design.optimiser.max_steps)) if progress else None
        results = run_design_batch(model, [r.setup for r in ready], design, solver, on_step=on_step)
    batch_info["wall_s"] = time.perf_counter() - start
    if model.device.is_cuda:
        batch_info["mempool_peak_GiB"] = wp.get_mempool_used_mem_high(model.device) / 2**30  # since the process started
    for r, result in zip(ready, results):
        _write(out, r, result, batch_info, settings, progress, per_face=batch_info["wall_s"] / batch_info["size"])


def _write(
    out: Path, ready: _Ready, result, batch_info: dict, settings: BatchSettings, progress, *, per_face, writer=None
) -> None:
    """Write one face's outputs and then its ``result.json`` (``per_face``: its time [s]); with a
    ``writer`` (a design), what is read from the device is read here and the files are written
    by the writer's thread."""
    folder = out / "faces" / ready.job.name
    problem = _evaluation_problem(result) if settings.evaluate_only else ""
    if problem:
        _fail(out, ready.job, "evaluation", ValueError(problem), progress)
        return
    try:
        if settings.evaluate_only:
            summary = write_fit(result, folder)
        else:
            result.placement = ready.placement
            outputs = design_outputs(result, formats=settings.formats)
    except Exception as exc:  # noqa: BLE001
        _fail(out, ready.job, "writing", exc, progress)
        return

    def write():
        try:
            written = summary if settings.evaluate_only else outputs.write(folder)
        except Exception as exc:  # noqa: BLE001
            _fail(out, ready.job, "writing", exc, progress)
            return
        _done(out, ready, written, batch_info, settings, progress, per_face)

    if writer is None:
        write()
    else:
        writer.submit(write)


def _evaluate(model, ready: list, solver_settings) -> list:
    """One batched solve of the placed templates (no optimisation): FitResults per face."""
    solver = SolverQuasiStatic(model, solver_settings)
    state, report = solver.solve(model.state())
    forces, _ = solver.elastic_forces(state.positions)
    measures = compute_measures(model, state.positions, forces)
    deformed, f = state.positions.numpy(), forces.numpy()
    return [
        FitResult(
            setup=r.setup,
            settings=solver_settings,
            report=report.select(k),
            deformed=deformed[k],
            forces=f[k],
            measures=measures[k],
        )
        for k, r in enumerate(ready)
    ]


def _evaluation_problem(result) -> str:
    """Why an evaluated fit cannot be scored, or ''."""
    status = result.report.status[0]
    if not result.measures.in_contact:
        return "the cushion does not touch the face"
    if status is not SolveStatus.CONVERGED:
        return f"the fit did not converge ({status.value}, relative residual {result.report.relative_residual[0]:.2e})"
    return ""


def _done(
    out: Path, ready: _Ready, summary: dict, batch_info: dict, settings: BatchSettings, progress, per_face: float
) -> None:
    if settings.evaluate_only:
        m = summary["measures"]
        measures = {
            "initial_E_leak": m["E_leak"],
            "initial_E_comf": m["E_comf"],
            "optimised_E_leak": None,
            "optimised_E_comf": None,
            "initial_total_force_N": m["total_force_N"],
            "optimised_total_force_N": None,
        }
        extra = {"valid": True, "steps": 0, "violations": [], "solve": summary["solve"]}
    else:
        t = summary["table1"]
        measures = {k: t[k] for k in MEASURE_COLUMNS}
        extra = {
            "valid": summary["valid"],
            "steps": summary["steps"],
            "stop": summary["stop"],
            "violations": summary["violations"],
            "placement": summary.get("placement"),  # the size and placement chosen first (None: as placed)
        }
    record = {
        "face": ready.job.name,
        "source": ready.job.source,
        "status": "done",
        "mode": "evaluate" if settings.evaluate_only else "design",
        "error": None,
        "stage": None,
        **measures,
        **extra,
        # How the scan was read where it was not as given (scaled, turned, smoothed, its
        # landmarks read again): a lab sees which faces to check.
        "face_notes": ready.setup.face.notes,
        "setup_time_s": ready.setup_seconds,
        "time_per_face_s": per_face,
        "batch": batch_info,
        "units": {"length": "mm", "force": "N", "pressure": "MPa", "E_comf": "MPa^2"},
    }
    _write_result(out, ready.job, record)
    if progress:
        progress.face(ok=True)


def _fail(out: Path, job: FaceJob, stage: str, exc: BaseException, progress) -> None:
    _write_failure(out, job, _Failure.of(stage, exc), progress)


def _write_failure(out: Path, job: FaceJob, failure: _Failure, progress) -> None:
    record = {
        "face": job.name,
        "source": job.source,
        "status": "failed",
        "stage": failure.stage,
        "error": failure.error,
        "traceback": failure.traceback,
    }
    _write_result(out, job, record)
    if progress:
        progress.face(ok=False)


def _write_result(out: Path, job: FaceJob, record: dict) -> None:
    atomic_write(out / "faces" / job.name / RESULT_FILE, lambda tmp: tmp.write_text(json.dumps(record, indent=2)))


# -- summary -------------------------------------------------------------------------------------
MEASURE_COLUMNS = (
    "initial_E_leak", "initial_E_comf", "optimised_E_leak", "optimised_E_comf", "initial_total_force_N",
    "optimised_total_force_N",
)  # fmt: skip
SUMMARY_COLUMNS = (
    "face", "status", "valid", "initial_E_leak", "optimised_E_leak", "initial_E_comf", "optimised_E_comf",
    "initial_total_force_N", "optimised_total_force_N", "steps", "setup_time_s", "time_per_face_s", "stage", "error",
    "source",
)  # fmt: skip


def write_summary(out: Path, jobs: list) -> list:
    """``summary.csv``, ``summary.json`` and ``summary.md`` of every job's result (pending: no result yet)."""
    out = Path(out)
    rows = []
    for job in jobs:
        path = out / "faces" / job.name / RESULT_FILE
        try:
            record = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            record = {"face": job.name, "status": "pending", "source": job.source}
        rows.append({c: record.get(c) for c in SUMMARY_COLUMNS})
    buffer = io.StringIO()
    writer = csv.DictWriter(buffer, fieldnames=SUMMARY_COLUMNS)
    writer.writeheader()
    writer.writerows(rows)
    atomic_write(out / "summary.csv", lambda tmp: tmp.write_text(buffer.getvalue()))
    done = [r for r in rows if r["status"] == "done"]
    totals = {
        "faces": len(rows),
        "done": len(done),
        "failed": sum(r["status"] == "failed" for r in rows),
        "pending": sum(r["status"] == "pending" for r in rows),
    }
    atomic_write(
        out / "summary.json",
        lambda tmp: tmp.write_text(
            json.dumps(
                {
                    "totals": totals,
                    "units": {"length": "mm", "force": "N", "pressure": "MPa", "E_comf": "MPa^2", "time": "s"},
                    "faces": rows,
                },
                indent=2,
            )
        ),
    )
    atomic_write(out / "summary.md", lambda tmp: tmp.write_text(_markdown(rows, totals)))
    return rows


def _num(value, spec: str = ".4g") -> str:
    return "-" if value is None else format(value, spec)


def _change(a, b) -> str:
    return "-" if a in (None, 0) or b is None else f"{100.0 * (b / a - 1.0):+.0f} %"


def _markdown(rows: list, totals: dict) -> str:
    lines = [
        "# Batch summary",
        "",
        f"{totals['faces']} faces: {totals['done']} done, {totals['failed']} failed, {totals['pending']} pending. "
        "Units: mm, N, MPa; times in seconds (per face: the batch's wall time / its size).",
        "",
        "| face | status | E_leak initial | E_leak optimised | change | E_comf initial [MPa²] | E_comf optimised | "
        "change | steps | time/face [s] | error |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- |",
    ]
    for r in rows:
        status = r["status"] if r["valid"] in (None, True) else "done (invalid)"
        lines.append(
            f"| {r['face']} | {status} | {_num(r['initial_E_leak'])} | {_num(r['optimised_E_leak'])} | "
            f"{_change(r['initial_E_leak'], r['optimised_E_leak'])} "
            f"| {_num(r['initial_E_comf'])} | {_num(r['optimised_E_comf'])} | "
            f"{_change(r['initial_E_comf'], r['optimised_E_comf'])} "
            f"| {_num(r['steps'], 'd')} | {_num(r['time_per_face_s'], '.2f')} | "
            f"{(r['error'] or '').replace('|', '/')} |"
        )
    return "\n".join(lines) + "\n"

"""A processing run: input bags -> depth bags in one output directory, one task per bag, in this
process, in ``workers`` local processes, or as Ray tasks (``ray``, an optional extra).

Each depth bag is written atomically and entered in the :class:`~hsm_ros.processing.manifest.Manifest`
as it finishes. With ``resume``, bags the manifest has finished under equal settings are kept and
the rest (failed, never started, or half-written when the run was stopped) are done again; the
temporary directories of bags an interrupted run was writing are removed first.

The image data depends on torch's thread count per worker (oneDNN splits its reductions by
thread): runs with equal ``threads`` give equal bytes, whatever the number of workers and
whether local or on Ray.
"""

from __future__ import annotations

import concurrent.futures
import multiprocessing
import os
import shutil
import signal
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from tqdm import tqdm

from ..choices import AUTO_BACKEND, EXPORTED_BACKENDS
from .bag import BagOutcome, build_matcher, process_bag
from .manifest import MANIFEST_NAME, Manifest
from .settings import ProcessSettings

if TYPE_CHECKING:
    from ..inference.matcher import StereoMatcher


@dataclass(frozen=True)
class Job:
    """One input bag and the name of its depth bag in the output directory."""

    source: Path
    name: str


def plan(inputs: Sequence[str | os.PathLike[str]], out: Path) -> list[Job]:
    """A job per input bag (a directory or an .mcap file), its depth bag named after it (an
    .mcap file's stem); ValueError for names two inputs share, for the output directory among the
    inputs, or for no inputs."""
    if not inputs:
        raise ValueError("no input bags")
    jobs = [Job(source=Path(path), name=Path(path).stem if Path(path).suffix == ".mcap" else Path(path).name)
            for path in inputs]
    names: dict[str, list[str]] = {}
    for job in jobs:
        names.setdefault(job.name, []).append(str(job.source))
    shared = {name: sources for name, sources in names.items() if len(sources) > 1}
    if shared:
        raise ValueError(f"inputs would share an output name: {shared}")
    for job in jobs:
        if job.source.resolve() == (out / job.name).resolve() or job.name == MANIFEST_NAME:
            raise ValueError(f"{job.source}: its depth bag would be written over it in {out}")
    return jobs


@dataclass
class Summary:
    """A run's account: the bags processed now, those kept from before (``resume``), and the
    seconds the run took."""

    outcomes: list[BagOutcome] = field(default_factory=list)
    kept: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def frames(self) -> int:
        return sum(outcome.frames for outcome in self.outcomes)

    @property
    def failed_bags(self) -> list[BagOutcome]:
        return [outcome for outcome in self.outcomes if not outcome.ok]

    def text(self) -> str:
        """The summary a user reads: bags, frames, frames per second, the backend that ran, every
        failure and why."""
        failed_frames = sum(len(outcome.failures) for outcome in self.outcomes)
        rate = self.frames / self.seconds if self.seconds > 0 else 0.0
        backends = sorted({outcome.backend for outcome in self.outcomes if outcome.backend is not None})
        lines = [f"{len(self.outcomes) - len(self.failed_bags)} bag(s) processed, {len(self.kept)} kept from before, "
                 f"{len(self.failed_bags)} failed; {self.frames} frame(s) in {self.seconds:.1f} s ({rate:.2f} "
                 f"frames/s), {failed_frames} frame(s) failed"
                 + (f"; backend {', '.join(backends)}" if backends else "")]
        for outcome in self.outcomes:
            if not outcome.ok:
                lines.append(f"  failed bag {outcome.input}: {outcome.error}")
            for failure in outcome.failures:
                where = "" if failure.stamp is None else f" at stamp {failure.stamp}"
                lines.append(f"  {outcome.input}{where}: {failure.reason}")
        return "\n".join(lines)


def run(inputs: Sequence[str | os.PathLike[str]], out: str | os.PathLike[str], settings: ProcessSettings, *,
        workers: int = 1, ray_address: str | None = None, resume: bool = False, overwrite: bool = False,
        progress: bool = True) -> Summary:
    """Process ``inputs`` into ``out`` (see the module). Without ``resume`` or ``overwrite``
    an output directory that already holds a depth bag of these inputs is refused (ValueError);
    ``overwrite`` redoes every bag. ``ray_address``: ``"local"`` starts a Ray instance on this
    machine, any other value is passed to ``ray.init`` (e.g. ``"auto"``, ``"ray://head:10001"``)."""
    started = time.perf_counter()
    out = Path(out)
    jobs = plan(inputs, out)
    if workers < 1:
        raise ValueError(f"workers must be >= 1, got {workers}")
    if resume and overwrite:
        raise ValueError("resume keeps finished bags and overwrite redoes them: give one")
    existing = [job.name for job in jobs if (out / job.name).exists()]
    if existing and not (resume or overwrite):
        raise ValueError(f"{out} already holds {', '.join(existing)}: pass --resume to go on or --overwrite to redo")
    out.mkdir(parents=True, exist_ok=True)
    _remove_staging(out, jobs)
    manifest = Manifest(out)
    manifest.write()
    summary = Summary()
    todo = []
    for job in jobs:
        if resume and manifest.done(job.name, settings):
            summary.kept.append(job.name)
        else:
            todo.append(job)

    def finished(job: Job, outcome: BagOutcome) -> None:
        manifest.record(job.name, outcome, settings)
        summary.outcomes.append(outcome)
        if progress:
            tqdm.write(f"{job.name}: " + (f"failed: {outcome.error}" if outcome.error else
                                          f"{outcome.frames} frame(s) in {outcome.seconds:.1f} s, "
                                          f"{len(outcome.failures)} failed"))

    if todo:
        parallel = ray_address is not None or workers > 1
        run_settings = _check_before_workers(settings) if parallel else settings
        try:
            if ray_address is not None:
                _run_ray(todo, out, run_settings, address=ray_address, finished=finished, progress=progress)
            elif workers == 1:
                _run_here(todo, out, settings, finished=finished, progress=progress)
            else:
                _run_pool(todo, out, run_settings, workers=workers, finished=finished, progress=progress)
        except BaseException:
            # Stopped (Ctrl-C, SIGTERM) or failed: the bags in flight were abandoned. What they
            # half-wrote goes, and so does a bag a worker moved into place whose outcome never
            # reached the manifest (--resume does it again): DIR holds what the manifest names.
            _remove_staging(out, todo)
            for job in todo:
                if job.name not in manifest.bags and (out / job.name).exists():
                    shutil.rmtree(out / job.name)
            raise
    summary.seconds = time.perf_counter() - started
    return summary


def _check_before_workers(settings: ProcessSettings) -> ProcessSettings:
    """A bad checkpoint or export as one error here, not one per bag in the workers; exported
    stages loaded here also leave the start-up cache that the workers on this machine load from.
    Returns what the workers run: ``backend: auto`` resolved here, once (said on stderr), so that
    workers sharing the cores do not each measure the candidates."""
    wanted = settings.matcher
    if wanted.exported is None and wanted.backend != AUTO_BACKEND:
        from ..inference.checkpoint import Weights

        Weights.load(wanted.weights)
        return settings
    matcher = wanted.build()
    _say_backend_choice(matcher)
    if wanted.backend != AUTO_BACKEND:
        return settings
    return replace(settings, matcher=replace(wanted, backend=matcher.backend, precision=matcher.precision,
                                             exported=wanted.exported if matcher.backend in EXPORTED_BACKENDS
                                             else None))


def _say_backend_choice(matcher: StereoMatcher) -> None:
    """``backend: auto``'s pick and why, one line on stderr (nothing for another backend)."""
    if matcher.backend_choice is not None:
        print(f"hsm_process: {matcher.backend_choice}", file=sys.stderr)


def _remove_staging(out: Path, jobs: list[Job]) -> None:
    """The temporary directories :class:`~hsm_ros.messages.BagWriter` leaves when a run is killed
    (``.<name>.<random>`` beside the bag): half-written bags are done again."""
    for job in jobs:
        for staging in out.glob(f".{job.name}.*"):
            if staging.is_dir():
                shutil.rmtree(staging)


def _run_here(jobs: list[Job], out: Path, settings: ProcessSettings, *,
              finished: Callable[[Job, BagOutcome], None], progress: bool) -> None:
    """One bag after another in this process, one matcher for all, a bar over the frames."""
    matcher = build_matcher(settings)
    _say_backend_choice(matcher)
    with tqdm(desc="frames", unit="frame", disable=not progress) as bar:
        for job in jobs:
            bar.set_postfix_str(job.name)
            finished(job, process_bag(job.source, out / job.name, settings, matcher=matcher,
                                      on_frame=lambda: bar.update(1)))


def _parallel_settings(settings: ProcessSettings, *, workers: int) -> ProcessSettings:
    """``settings`` with the cores shared out among ``workers`` where no thread count is given."""
    if settings.threads is not None:
        return settings
    return replace(settings, threads=max(1, (os.cpu_count() or 1) // workers))


_WORKER_MATCHER: StereoMatcher | None = None


def _start_worker(settings: ProcessSettings) -> None:
    global _WORKER_MATCHER
    # The parent decides when the run stops (a terminal's Ctrl-C reaches the whole process
    # group): a worker that took SIGINT itself would die mid-bag or start the next one regardless.
    for number in (signal.SIGINT, signal.SIGTERM):
        signal.signal(number, signal.SIG_IGN)
    _WORKER_MATCHER = build_matcher(settings)


def _worker_job(job: Job, target: Path, settings: ProcessSettings) -> BagOutcome:
    assert _WORKER_MATCHER is not None, "worker started without its matcher"
    return process_bag(job.source, target, settings, matcher=_WORKER_MATCHER)


def _run_pool(jobs: list[Job], out: Path, settings: ProcessSettings, *, workers: int,
              finished: Callable[[Job, BagOutcome], None], progress: bool) -> None:
    """A bag per task on ``workers`` spawned processes, each with its own matcher."""
    settings = _parallel_settings(settings, workers=workers)
    context = multiprocessing.get_context("spawn")  # torch's threads do not survive a fork
    with concurrent.futures.ProcessPoolExecutor(max_workers=min(workers, len(jobs)), mp_context=context,
                                                initializer=_start_worker, initargs=(settings,)) as pool:
        futures = {pool.submit(_worker_job, job, out / job.name, settings): job for job in jobs}
        recorded: set[str] = set()

        def record(job: Job, outcome: BagOutcome) -> None:
            recorded.add(job.name)
            finished(job, outcome)

        try:
            _collect(futures, finished=record, progress=progress)
        except BaseException:
            # No bag starts after this: the workers ignore signals, so they are ended here; the
            # outcomes that came back meanwhile are still recorded.
            processes = list(getattr(pool, "_processes", {}).values())  # the executor has no public handle
            pool.shutdown(wait=False, cancel_futures=True)
            for process in processes:
                process.terminate()
            for process in processes:
                process.join(timeout=10)
            for future, job in futures.items():
                if job.name not in recorded and future.done() and not future.cancelled() and future.exception() is None:
                    record(job, future.result())
            raise


def _collect(futures: dict[Any, Job], *, finished: Callable[[Job, BagOutcome], None], progress: bool) -> None:
    with tqdm(total=len(futures), desc="bags", unit="bag", disable=not progress) as bar:
        for future in concurrent.futures.as_completed(futures):
            job = futures[future]
            try:
                outcome = future.result()
            except (concurrent.futures.process.BrokenProcessPool, RuntimeError, OSError) as error:
                outcome = BagOutcome(input=str(job.source), output="", error=f"worker failed: {error!r}")
            finished(job, outcome)
            bar.update(1)
            bar.set_postfix(frames=outcome.frames)


def _ray_job(source: str, target: str, settings: ProcessSettings) -> BagOutcome:
    """A Ray task: one bag, with its own matcher."""
    return process_bag(Path(source), Path(target), settings, matcher=build_matcher(settings))


def _run_ray(jobs: list[Job], out: Path, settings: ProcessSettings, *, address: str,
             finished: Callable[[Job, BagOutcome], None], progress: bool) -> None:
    """A Ray task per bag, each on ``settings.threads`` CPUs (1 where not given); the output
    directory must be one every node writes to, and the weights and exported stages given ones
    every node reads (shared storage)."""
    try:
        import ray
    except ImportError as error:
        raise ValueError("Ray is not installed: pip install 'hsm_ros[cluster]'") from error
    threads = settings.threads or 1
    # A task may run on another node, in another working directory: it gets absolute paths.
    settings = replace(settings, threads=threads, matcher=replace(
        settings.matcher, weights=_absolute(settings.matcher.weights), exported=_absolute(settings.matcher.exported)))
    started_here = not ray.is_initialized()
    if started_here and address == "local":
        ray.init(num_cpus=os.cpu_count(), include_dashboard=False, log_to_driver=False)
    elif started_here:
        ray.init(address=address, log_to_driver=False)
    try:
        task = ray.remote(num_cpus=threads)(_ray_job)
        pending = {task.remote(str(job.source), str(out.resolve() / job.name), settings): job for job in jobs}
        with tqdm(total=len(pending), desc="bags (ray)", unit="bag", disable=not progress) as bar:
            try:
                _collect_ray(ray, pending, finished=finished, bar=bar)
            except BaseException:
                ready, running = ray.wait(list(pending), num_returns=len(pending), timeout=0)
                for reference in running:  # stopped: nothing of the run goes on
                    ray.cancel(reference, force=True)
                for reference in ready:  # what ended meanwhile is still recorded
                    try:
                        finished(pending[reference], ray.get(reference))
                    except ray.exceptions.RayError:
                        pass  # its output, if any, is removed with the unrecorded ones
                raise
    finally:
        if started_here:
            ray.shutdown()


def _absolute(path: str | None) -> str | None:
    """``path`` made absolute against this process's working directory (None stays None)."""
    return None if path is None else str(Path(path).resolve())


def _collect_ray(ray: Any, pending: dict[Any, Job], *, finished: Callable[[Job, BagOutcome], None], bar: tqdm) -> None:
    """Each Ray task's outcome as it ends (``pending`` shrinks as they do)."""
    while pending:
        ready, _ = ray.wait(list(pending), num_returns=1)
        for reference in ready:
            job = pending.pop(reference)
            try:
                outcome = ray.get(reference)
            except ray.exceptions.RayError as error:  # the task or its node died
                outcome = BagOutcome(input=str(job.source), output="", error=f"Ray task failed: {error}")
            finished(job, outcome)
            bar.update(1)
            bar.set_postfix(frames=outcome.frames)

"""The stages' file-level bundle checks, run in a separate process.

The deep checks that stage packages register (``open_bundle(deep=True)``) read images,
COLMAP models and meshes with native libraries (OpenImageIO, pycolmap, trimesh/embreex).
Loading those into a long-lived server process has two costs: pycolmap installs glog's
native failure-signal handler, which turns a plain SIGTERM into ``*** Aborted ... stack
trace`` and a signal exit, and a decoder that crashes on a hostile file takes the whole
server with it. :func:`open_checked_bundle` therefore runs the deep checks in a spawned
checker process (kept for the next bundle) and opens the bundle in the caller's process
with the cheap checks only. A checker that dies is replaced and the bundle checked again;
one that kills the checker twice is reported as a problem instead of a crash.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import threading
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

from relight.pipeline.bundle import Bundle, BundleError, BundleLimits, Problem, open_bundle
from relight.pipeline.executor import DEFAULT_PLUGINS, load_plugins

CHECKER_PROCESSES = 2
"""Bundles checked at once by one server process."""

CHECK_ATTEMPTS = 2
"""A checker that dies on a bundle twice (not once: it may have been killed) means the
bundle crashed it."""
_DEFAULT_LIMITS = BundleLimits()
_lock = threading.Lock()
_pool: cf.ProcessPoolExecutor | None = None


def _deep_problems(root: str, limits: BundleLimits, plugins: tuple[str, ...]) -> list[Problem]:
    """In the checker process: every problem the deep checks find (empty when none)."""
    try:
        open_bundle(Path(root), limits=limits, deep=True, plugins=plugins).close()
    except BundleError as exc:
        return list(exc.problems)
    return []


def _checker() -> cf.ProcessPoolExecutor:
    global _pool
    with _lock:
        if _pool is None:
            _pool = cf.ProcessPoolExecutor(
                CHECKER_PROCESSES, mp_context=multiprocessing.get_context("spawn")
            )
        return _pool


def _discard(pool: cf.ProcessPoolExecutor) -> None:
    global _pool
    with _lock:
        if _pool is pool:
            _pool = None
    pool.shutdown(wait=False, cancel_futures=True)


def deep_check(
    root: Path, limits: BundleLimits = _DEFAULT_LIMITS, plugins: tuple[str, ...] = DEFAULT_PLUGINS
) -> list[Problem]:
    """The deep checks' problems for the unpacked bundle folder ``root``, found by the
    checker process; a checker that dies reading it is a problem too (a damaged file)."""
    for _ in range(CHECK_ATTEMPTS):
        pool = _checker()
        try:
            return pool.submit(_deep_problems, str(root), limits, plugins).result()
        except BrokenProcessPool:  # killed from outside, or by the bundle: try once more
            _discard(pool)
    return [Problem("bundle", "a file check crashed while reading the bundle (damaged file?)")]


def open_checked_bundle(
    root: Path,
    *,
    limits: BundleLimits = _DEFAULT_LIMITS,
    plugins: tuple[str, ...] = DEFAULT_PLUGINS,
) -> Bundle:
    """``open_bundle(root, deep=True)`` with the deep checks in the checker process."""
    problems = deep_check(root, limits, plugins)
    if problems:
        raise BundleError(problems)
    return open_bundle(root, limits=limits, deep=False, plugins=plugins)


def start_checker(plugins: tuple[str, ...] = DEFAULT_PLUGINS) -> None:
    """Start the checker processes and import the stage packages in them now (a server's
    start-up), so that the first upload after a restart does not wait for them."""
    pool = _checker()
    try:
        for future in [pool.submit(load_plugins, plugins) for _ in range(CHECKER_PROCESSES)]:
            future.result()
    except BrokenProcessPool:
        _discard(pool)  # started again by the first check


def shutdown_checker() -> None:
    """Stop the checker processes (a server's shutdown)."""
    global _pool
    with _lock:
        pool, _pool = _pool, None
    if pool is not None:
        pool.shutdown(wait=True, cancel_futures=True)

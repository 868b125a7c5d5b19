"""Closed-loop benchmark suite: graded terrain tasks as data, physics certificates, resumable runs.

One import for the suite's API; the code lives in :mod:`vertiplan.bench`, one job a module:
``suite`` (tasks, suites v1 / v2), ``certificates`` (primitive search, replay), ``records`` (the
JSON-lines store), ``runner`` (episodes, the resumable parallel run), ``report`` (intervals, paired
tests, markdown). This module re-exports their public names (``from vertiplan import bench_suite as bs``).

    suite = load_suite("benchmarks/suites/closed_loop_v1.json")    # versioned task list
    task = suite.tasks[0]
    world, seen, start, goal = build_task(task)                    # sim map, planner map, (x,y,yaw), Goal
    cert = certify(task, budget=400)                               # physics search in MuJoCo
    rec = run_one(EpisodeSpec(task, "kinematic-mppi", {"K": 64, "H": 15}, seed=0))
    run_suite(specs, "runs/cl.jsonl", workers=2)                   # resumable, one JSON line per episode
    summary = summarize(records)                                   # Wilson CIs, failure mix, McNemar

A task is (generator, params, seed, start, goal, max_time) plus optional sensor artifacts that only
the planner sees (the simulated world stays the clean map). A task counts towards a pipeline's
score only when it is certified passable: :func:`certify` searches motion primitives in the
simulator itself and stores the actions of a run that reaches the goal; :func:`verify_certificate`
replays them. Uncertified tasks are reported apart.

Records are appended to a JSON-lines file with one ``write`` per record followed by ``fsync``, by the
one process that owns the file; a run killed at any moment loses at most the episodes in flight
(a torn last line is detected and dropped on resume), and a resumed run skips every recorded key.
"""

from __future__ import annotations

from vertiplan.bench.certificates import (  # noqa: F401
    PRIMITIVE_STEPS,
    PRIMITIVES,
    certificates_from_records,
    certified_tasks,
    certify,
    decode_actions,
    encode_actions,
    load_certificates,
    verify_certificate,
)
from vertiplan.bench.records import (  # noqa: F401
    RecordsWarning,
    append_record,
    read_records,
    warn_records,
)
from vertiplan.bench.report import (  # noqa: F401
    markdown,
    mcnemar_exact,
    on_common_tasks,
    pivot_markdown,
    pooled_markdown,
    row_name,
    summarize,
    wilson,
)
from vertiplan.bench.runner import (  # noqa: F401
    OUTCOME_FIELDS,
    EpisodeSpec,
    run_one,
    run_suite,
)
from vertiplan.bench.suite import (  # noqa: F401
    FAILURES,
    SUITE_FORMAT,
    V2_BOULDERS,
    V2_MAX_TIME,
    Suite,
    Task,
    build_task,
    load_suite,
    make_suite_v1,
    make_suite_v2,
    save_suite,
)

__all__ = [
    "SUITE_FORMAT",
    "FAILURES",
    "Task",
    "Suite",
    "load_suite",
    "save_suite",
    "build_task",
    "make_suite_v1",
    "V2_BOULDERS",
    "V2_MAX_TIME",
    "make_suite_v2",
    "PRIMITIVES",
    "PRIMITIVE_STEPS",
    "certify",
    "encode_actions",
    "decode_actions",
    "verify_certificate",
    "certificates_from_records",
    "load_certificates",
    "certified_tasks",
    "RecordsWarning",
    "warn_records",
    "read_records",
    "append_record",
    "EpisodeSpec",
    "run_one",
    "OUTCOME_FIELDS",
    "run_suite",
    "wilson",
    "mcnemar_exact",
    "row_name",
    "on_common_tasks",
    "summarize",
    "pivot_markdown",
    "pooled_markdown",
    "markdown",
]

"""``cpi2 bench``: every throughput figure of the project, measured back to back in one run.

:func:`run_bench` returns one dict (the CLI prints it as JSON; progress goes to stderr):

* in-process (:mod:`~cpi2_ros.bench.inprocess`): ``numba_compile_s`` (compiling the kernels of
  D = 2 in a fresh process with an empty kernel cache) and ``numba_cache_load_s`` (a second fresh
  process loading them from that cache), then a warm-up excluded from the rest;
  ``inprocess_rollouts_per_s`` (*whole* rollouts: 10 seeds x 60 C-DMP parameter vectors in, their
  schedules, the plant under eq. (1), trajectories and per-step costs out, in the learning loop's
  reused buffers; median of repeated calls), ``inprocess_kernel_rollouts_per_s`` (the same
  rollouts from given schedules, :func:`~cpi2_ros.core.engine.rollout`: the kernel alone),
  ``_d3`` and ``_d6`` variants of both (the via-points task in D = 3 and 6),
  ``inprocess_rollouts_per_s_fresh_arrays`` (whole, new output arrays every call),
  ``inprocess_rollouts_per_s_batch_10`` (whole, 10 at a time: one PoWER update of 10 seeds),
  ``inprocess_rollouts_per_s_numpy`` (whole, numpy engine), ``reproduce_via_points_wall_s`` (the
  whole :func:`~cpi2_ros.core.experiment.reproduce` of the via-point task, nothing excluded but the
  compile) and, unless ``quick``, ``reproduce_via_points_wall_s_numpy`` (the same with the numpy
  engine);
* ROS 2 (unless ``inprocess_only``), in 10 rounds (1 if ``quick``; ``rounds`` sets it) of: a
  ping-pong, the 1- or 2-worker graph run, a ping-pong, the other graph run, a ping-pong, the
  lockstep loop, a ping-pong, two ping-pongs at once, a ping-pong (the graphs in alternating
  order; :mod:`~cpi2_ros.bench.rounds`); each figure is the median over the rounds, and each
  ratio is taken against the mean of the two ping-pongs right around what it compares (a shared
  machine drifts from second to second):
  ``rclpy_pingpong_roundtrips_per_s`` (a bare two-process rclpy ping-pong with the lockstep's
  message types, QoS, executor, spin loop, raw subscriptions and codecs: serialized bytes out;
  :mod:`~cpi2_ros.bench.pingpong`), ``rclpy_pingpong_messages_roundtrips_per_s`` and
  ``graph_vs_pingpong_messages`` (the same ping-pong publishing rclpy messages, measured last in
  each round), ``graph_steps_per_s`` and ``graph_s_per_rollout`` (the three-node graph through
  :func:`~cpi2_ros.ros.launcher.run_graph`, 150 rollouts; :mod:`~cpi2_ros.bench.graph`),
  ``graph_vs_pingpong``, ``bag_bytes_per_step``, ``bag_payload_bytes_per_step``,
  ``workers_speedup_2``, ``graph_2_workers_vs_pingpong`` (the 2-worker graph's steps/s against
  its ping-pongs), the CPU time each process spends per step, ``lockstep_steps_per_s`` and
  ``lockstep_vs_pingpong`` (the loop alone: 20,000-step rollouts through the same simulator and
  controller nodes, driven by a bare process, :func:`measure_lockstep`),
  ``pingpong_2_pairs_scaling`` (two ping-pongs at once, pinned as two workers are, against one:
  :func:`measure_pingpong_pairs`) and ``workers_speedup_2_vs_pingpong_2_pairs``
  (``workers_speedup_2`` against that, per round), and the per-round values (``*_by_round``);
  ``*_per_step_topics`` figures repeat the 1-worker graph with the learner also recording the
  per-step ``state`` and ``command`` topics (``cpi2 run --record state command``), against
  ``rclpy_pingpong_recorded_roundtrips_per_s`` (the ping-pong with a third process recording
  both topics as that learner does) in ``graph_vs_recorded_pingpong``;
  ``rclpy_pingpong_reliable_roundtrips_per_s`` is the ping-pong with reliable publishers and
  subscriptions (the graph's per-step topics are best effort unless recorded).  The ping-pong
  peers share one CPU, as ``cpi2 run`` pins a worker's simulator and controller; unless
  ``quick``, ``*_unpinned`` figures repeat the ping-pong and the 1-worker graph without any CPU
  affinity; ``graph_composed_steps_per_s``, ``graph_composed_2_workers_steps_per_s``,
  ``graph_composed_vs_graph`` and ``graph_composed_vs_pingpong_composed`` measure
  ``cpi2 run --compose`` (each worker's two nodes in one process) once, against a ping-pong
  whose two nodes share one process (``rclpy_pingpong_composed_roundtrips_per_s``);
  ``other_cores_busy_by_round``, ``quiet_rounds``, ``graph_vs_pingpong_quiet`` and
  ``workers_speedup_2_quiet`` say how much the rest of the machine took during each round's
  graph runs, and give the two ratios over the rounds it left alone
  (:func:`~cpi2_ros.bench.report.load_figures`);
* the learner measured alone (also alone with ``only="learner"``, ``cpi2 bench --only learner``;
  :func:`~cpi2_ros.bench.report.learner_figures`): a 2005-rollout run (100 if ``quick``) with two
  engine workers (:mod:`~cpi2_ros.ros.engine_worker_node`: rollouts computed whole, so the
  learner always has a report to handle), ``learner_cpu_per_report_us`` (the learner process's
  CPU time over its learning window per ``rollout/done`` report, evaluations included),
  ``learner_max_reports_per_s`` (1e6 / that: the reports per second one learner core allows),
  both with report-only bags and, as ``*_steps``, with the default bags that hold every step,
  ``graph_engine_rollouts_per_s`` (what that run reached), ``learner_cores_busy`` and
  ``engine_worker_cpu_per_report_us``;
* ``executor``, ``machine`` and ``workload`` (what was run, so that quick and full runs are
  never confused; :mod:`~cpi2_ros.bench.machine`); ``workload.graph_record`` is what the
  rounds', composed and unpinned graph runs recorded (``run_bench(record=...)``, ``cpi2 bench
  --record``; default ``cpi2 run``'s), and each graph result says its own in ``record``.

Every ROS process gets its own ``ROS_DOMAIN_ID`` (``domain_base`` + 0..14, default 60..74) with
localhost discovery, and is reaped before the function returns
(:mod:`~cpi2_ros.bench.processes`).

``python -m cpi2_ros.bench --pingpong-peer echo|drive|record|both`` runs one end of the
ping-pong (:mod:`~cpi2_ros.bench.peers`), ``--lockstep-driver`` the lockstep loop's driver.
"""

from .graph import bag_stats, measure_graph
from .inprocess import measure_inprocess_rollouts, measure_numba_compile, measure_reproduce
from .lockstep import measure_lockstep
from .machine import configured_executor, graph_executors, machine_info
from .pingpong import measure_pingpong, measure_pingpong_pairs
from .report import run_bench

__all__ = [
    'bag_stats',
    'configured_executor',
    'graph_executors',
    'machine_info',
    'measure_graph',
    'measure_inprocess_rollouts',
    'measure_lockstep',
    'measure_numba_compile',
    'measure_pingpong',
    'measure_pingpong_pairs',
    'measure_reproduce',
    'run_bench',
]

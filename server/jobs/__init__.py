"""Jobs: training, evaluation and export runs launched over REST, run as child processes or Ray jobs.

``service.JobService`` (queue, scheduler, state in the index), ``kinds`` (typed parameters and how
a kind becomes a command), ``builtin`` (``train``, ``lerobot-train``, ``export``), ``backends``
(local child processes, Ray Job Submission), ``progress`` (JSONL and lerobot log readers), ``cli``
(the child programs ``export-dataset`` and ``lerobot-train-job``). The REST routes are the thin
router ``server.api.jobs``; the guide is ``docs/jobs.md``.
"""

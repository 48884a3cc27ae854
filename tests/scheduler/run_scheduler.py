"""A scheduler without a bus, as a real process for the kill/restart tests.

usage (from the repository root): python -m tests.scheduler.run_scheduler DB [--submit KIND JSON_PARAMS]... ; prints 'ready' then runs
until killed, printing one line per job event.
"""

from __future__ import annotations

import json
import sys
import time

from services.scheduler.queue import JobQueue
from services.scheduler.runner import Scheduler


def main() -> None:
    db = sys.argv[1]
    args = sys.argv[2:]
    sched = Scheduler(JobQueue(db), publish=lambda ev: print(f"event {ev.job_id} {ev.state} {ev.step}", flush=True),
                      poll_s=0.05)
    while args:
        if args[0] != "--submit":
            raise SystemExit(f"expected --submit KIND JSON, got {args[0]!r}")
        print("submitted", sched.submit(args[1], json.loads(args[2])), flush=True)
        args = args[3:]
    sched.start()
    print("ready", flush=True)
    while True:
        time.sleep(1)


if __name__ == "__main__":
    main()

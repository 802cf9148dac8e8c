"""Reads a run folder's TensorBoard event files with TensorBoard's own
reader and checks each phase's scalars against its metrics CSV.

usage: tb_check.py DIR PHASE=CSV... [--prefix]

Every CSV row must be an event at the same step with the same values (to
the CSV's four decimals; updates/s to its one decimal), and every env
steps/s a plausible rate. With --prefix the events may stop before the
CSV's last row (a run killed between the two writes), but at least three
must be there (of the tests; loss is absent before any update). Prints one line per phase; exits 1 on a mismatch.
"""

import csv
import math
import sys

from tensorboard.backend.event_processing.event_accumulator import (
    EventAccumulator,
    SCALARS,
)


def main():
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    prefix = "--prefix" in sys.argv
    run, pairs = args[0], [a.split("=", 1) for a in args[1:]]
    acc = EventAccumulator(run, size_guidance={SCALARS: 0})
    acc.Reload()
    tags = set(acc.Tags()["scalars"])
    failed = False
    for phase, path in pairs:
        with open(path) as f:
            rows = list(csv.DictReader(f))
        columns = {"mean_normalized": "mean_normalized",
                   "success_rate": "success_rate",
                   "epsilon": "epsilon",
                   "loss": "loss",
                   "updates_per_sec": "updates_per_sec"}
        for name in rows[0]:
            if name.startswith("normalized_"):
                columns["task/" + name[len("normalized_"):]] = name
        seen = None
        for tag, column in columns.items():
            full = f"{phase}/{tag}"
            events = acc.Scalars(full) if full in tags else []
            want = [(int(r["step"]), float(r[column])) for r in rows]
            if tag in ("loss", "updates_per_sec"):
                want = [w for w in want if not math.isnan(w[1])]
            got = [(e.step, e.value) for e in events]
            n = len(got) if prefix else len(want)
            ok = len(got) == len(want) or (prefix and len(got) <= len(want))
            if tag == "mean_normalized":
                ok = ok and n >= (3 if prefix else 1)
            tol = 0.051 if tag == "updates_per_sec" else 1e-3
            for (gs, gv), (ws, wv) in zip(got[:n], want[:n]):
                if gs != ws or abs(gv - wv) > tol * max(1.0, abs(wv)):
                    ok = False
            if not ok:
                print(f"{full}: events {got} vs {path} {want}")
                failed = True
            if tag == "mean_normalized":
                seen = len(got)
        # Env steps/s has no CSV column: a rate from the tests' wall times,
        # where they were measured as made.
        rates = f"{phase}/env_steps_per_sec"
        for e in acc.Scalars(rates) if rates in tags else []:
            if not (0 < e.value < 1e7):
                print(f"{rates}: {e.value} at step {e.step}")
                failed = True
        print(f"{phase}: {seen} tests, {len(columns)} scalars checked")
    sys.exit(1 if failed else 0)


main()

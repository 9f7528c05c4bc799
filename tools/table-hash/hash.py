#!/usr/bin/env python3
"""Hash every committed table of an ott3r workdir, to show that a refactor left them alone.

    tools/table-hash/hash.py WORKDIR [WORKDIR2]

Per `<stage>/<output>/`: the SHA-256 of its Parquet files' bytes, and the SHA-256 of its rows
with the columns that measure the machine (wall-clock seconds, throughput, memory) left out,
since those differ on every run of the same code. With two workdirs it prints the tables whose
row hash differs (and says whether the bytes differ too). Needs pyarrow (`pip install pyarrow`).
"""
import hashlib
import json
import os
import sys

import pyarrow.parquet as pq

# Columns that are measurements of the run, not results of the method.
VOLATILE = {
    "samples_per_s", "seconds", "elapsed_s", "step_seconds", "wall_s", "ms_per_view",
    "peak_rss_mib", "base_rss_mib", "device_peak_mib", "data_seconds", "step_s",
}


def committed_parts(workdir, stage, output):
    """The output's Parquet files in the order its commit (`_stage.json`) lists them: part
    files are named by their key, so a listing's order is not the dataset's."""
    try:
        record = json.load(open(os.path.join(workdir, stage, "_stage.json")))
        parts = record["outputs"][output]["parts"]
    except (OSError, KeyError, ValueError):
        return []
    return [os.path.join(workdir, p["key"]) for p in parts]


def tables(workdir):
    out = {}
    for stage in sorted(os.listdir(workdir)):
        sdir = os.path.join(workdir, stage)
        if stage.startswith("_") or not os.path.isdir(sdir):
            continue
        for output in sorted(os.listdir(sdir)):
            odir = os.path.join(sdir, output)
            if not os.path.isdir(odir):
                continue
            files = committed_parts(workdir, stage, output)
            if not files:
                continue
            raw = hashlib.sha256()
            rows = hashlib.sha256()
            n = 0
            dropped = set()
            for p in files:
                raw.update(open(p, "rb").read())
                t = pq.read_table(p)
                keep = [c for c in t.column_names if c not in VOLATILE]
                dropped |= set(t.column_names) - set(keep)
                t = t.select(keep)
                n += t.num_rows
                rows.update(json.dumps(t.schema.names).encode())
                for batch in t.to_batches():
                    rows.update(json.dumps(batch.to_pylist(), default=str, sort_keys=True).encode())
            out[f"{stage}/{output}"] = (raw.hexdigest()[:16], rows.hexdigest()[:16], n, sorted(dropped))
    return out


def main():
    a = tables(sys.argv[1])
    if len(sys.argv) == 2:
        for k, (raw, rows, n, dropped) in a.items():
            extra = f"  (without {', '.join(dropped)})" if dropped else ""
            print(f"{k:40s} {n:8d} rows  bytes {raw}  rows {rows}{extra}")
        return
    b = tables(sys.argv[2])
    same = 0
    for k in sorted(set(a) | set(b)):
        if k not in a or k not in b:
            print(f"{k}: only in {'first' if k in a else 'second'}")
        elif a[k][1] != b[k][1]:
            print(f"{k}: rows differ ({a[k][2]} vs {b[k][2]} rows; bytes {'differ' if a[k][0] != b[k][0] else 'equal'})")
        else:
            same += 1
            note = "bytes equal" if a[k][0] == b[k][0] else f"bytes differ only in {', '.join(a[k][3]) or 'encoding'}"
            print(f"{k}: rows equal, {note}")
    print(f"{same} of {len(set(a) | set(b))} tables with equal rows")


if __name__ == "__main__":
    main()

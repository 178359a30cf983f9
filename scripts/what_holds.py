#!/usr/bin/env python3
"""README's "What holds" table from the documented experiments' findings.json, one column per scene:

    python3 scripts/what_holds.py NAME=DIR [NAME=DIR ...] > table.md

Each cell is the finding's statistic over the seeds, its 95 % interval and its verdict, exactly as
findings.json holds them (nothing is recomputed); a finding a scene does not have reads "—". Rows keep
the first scene's order, then any finding only later scenes have.
"""

import json
import os
import sys


def cell(f):
    if f.get("ratio") is None:
        return f"unmeasured ({f.get('numbers', '')}) **{f['verdict']}**"
    lo, hi = f["ci95"] if f.get("ci95") else (None, None)
    interval = f" ({lo:.3f}–{hi:.3f})" if lo is not None else ""
    return f"{f['ratio']:.3f}{interval} **{f['verdict']}**"


def main():
    scenes = []
    for arg in sys.argv[1:]:
        name, _, d = arg.partition("=")
        if not d:
            sys.exit(f"what_holds.py: give NAME=DIR, not '{arg}'")
        with open(os.path.join(d, "findings.json")) as fh:
            scenes.append((name, {f["finding"]: f for f in json.load(fh)}))
    if not scenes:
        sys.exit(__doc__)
    order = []
    for _, found in scenes:
        order += [k for k in found if k not in order]
    print("| finding | " + " | ".join(n for n, _ in scenes) + " |")
    print("|---|" + "---|" * len(scenes))
    for k in order:
        cells = [cell(found[k]) if k in found else "—" for _, found in scenes]
        print(f"| {k} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()

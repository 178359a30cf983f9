#!/usr/bin/env bash
# Checks that every table README.md quotes from a committed table equals that table.
#
#   bash scripts/check_docs.sh [ROOT]     # ROOT: the checkout to check (default: this one)
#
# The convention: a quoted table has, on the line directly above its header row, a marker naming
# the committed file it quotes (a path relative to ROOT), and optionally the columns it quotes:
#
#   <!-- table: docs/experiments/cornell/table2.md -->
#   <!-- table: docs/experiments/amqs/cornell/table2.md columns: method,faults,avg RMSE,worst frame -->
#
# Without `columns:` the README table's header must equal the header of a table in that file; with
# it, the README table's header must be exactly those columns (names as in the file's header, split
# on commas, so a name cannot hold a comma), and they are taken by name from every table in the file
# whose header has them all. Each data row of the README table (cells trimmed) must then equal a row
# of the file's table(s) in those columns; the README may quote a subset of the rows, in any order.
#
# Fails (exit 1), printing `README.md:LINE: …` with what was expected and what was found, when a row
# matches no row of its source, a header differs, a marker names a missing file or a file with no
# table of those columns, a marker is not directly followed by a table, or a README table whose
# header is that of a committed docs/experiments/**/table2.md or stress.md has no marker.
set -euo pipefail
ROOT="${1:-$(cd "$(dirname "$0")/.." && pwd)}"
[ -f "$ROOT/README.md" ] || { echo "check_docs: no README.md in $ROOT" >&2; exit 2; }

python3 - "$ROOT" <<'PY'
import os, re, sys

root = sys.argv[1]
readme = "README.md"
MARKER = re.compile(r"^<!--\s*table:\s*(\S+)(?:\s+columns:\s*(.*?))?\s*-->\s*$")


def cells(line):
    t = line.strip()
    if t.startswith("|"):
        t = t[1:]
    if t.endswith("|"):
        t = t[:-1]
    return [c.strip() for c in t.split("|")]


def is_separator(row):
    return bool(row) and all(re.fullmatch(r":?-{3,}:?", c) for c in row)


def tables(lines):
    """(header line index, header cells, [(line index, cells)]) for each markdown table."""
    out, i = [], 0
    while i < len(lines):
        if lines[i].lstrip().startswith("|") and i + 1 < len(lines) and is_separator(cells(lines[i + 1])):
            head, rows, j = cells(lines[i]), [], i + 2
            while j < len(lines) and lines[j].lstrip().startswith("|"):
                rows.append((j, cells(lines[j])))
                j += 1
            out.append((i, head, rows))
            i = j
        else:
            i += 1
    return out


def read(path):
    with open(path, encoding="utf-8") as f:
        return f.read().splitlines()


errors = []
checked_tables = checked_rows = 0
lines = read(os.path.join(root, readme))
readme_tables = {t[0]: t for t in tables(lines)}

# Headers of the committed tables that must not be quoted without a marker.
committed_headers = {}
for dirpath, _, files in os.walk(os.path.join(root, "docs", "experiments")):
    for name in files:
        if name in ("table2.md", "stress.md"):
            p = os.path.join(dirpath, name)
            for _, head, _ in tables(read(p)):
                committed_headers.setdefault(tuple(head), os.path.relpath(p, root))

marked = set()
for n, line in enumerate(lines):
    m = MARKER.match(line)
    if not m:
        continue
    where = f"{readme}:{n + 1}"
    src, cols = m.group(1), m.group(2)
    t = readme_tables.get(n + 1)
    if t is None:
        errors.append(f"{where}: marker for {src} is not directly followed by a table")
        continue
    marked.add(n + 1)
    _, head, rows = t
    path = os.path.join(root, src)
    if not os.path.isfile(path):
        errors.append(f"{where}: marker names {src}, which does not exist")
        continue
    src_tables = tables(read(path))
    if cols is not None:
        want = [c.strip() for c in cols.split(",")]
        if head != want:
            errors.append(f"{readme}:{n + 2}: header of the table quoting {src}\n"
                          f"    expected (marker's columns): | {' | '.join(want)} |\n"
                          f"    found:                       | {' | '.join(head)} |")
            continue
    else:
        want = head
    source_rows = []
    for _, shead, srows in src_tables:
        if cols is None:
            if shead != want:
                continue
            source_rows += [r for _, r in srows]
        elif all(c in shead for c in want):
            idx = [shead.index(c) for c in want]
            source_rows += [[r[k] if k < len(r) else "" for k in idx] for _, r in srows]
    if not any((shead == want) if cols is None else all(c in shead for c in want)
               for _, shead, _ in src_tables):
        errors.append(f"{readme}:{n + 2}: {src} has no table with the header | {' | '.join(want)} |"
                      + ("" if cols is not None else " (name the quoted columns with `columns:`)"))
        continue
    checked_tables += 1
    for ln, row in rows:
        checked_rows += 1
        if row in source_rows:
            continue
        # The nearest source row: most equal cells, leading cells (method, faults, …) first.
        def score(r):
            lead = 0
            for a, b in zip(r, row):
                if a != b:
                    break
                lead += 1
            return (sum(a == b for a, b in zip(r, row)), lead)
        best = max(source_rows, key=score) if source_rows else []
        diff = [f"{want[k]}: expected {best[k]!r}, found {row[k] if k < len(row) else ''!r}"
                for k in range(len(want)) if k < len(best) and (k >= len(row) or best[k] != row[k])]
        errors.append(f"{readme}:{ln + 1}: row matches no row of {src}\n"
                      f"    expected (nearest): | {' | '.join(best)} |\n"
                      f"    found:              | {' | '.join(row)} |\n"
                      f"    differs in {'; '.join(diff) if diff else 'its number of cells'}")

for start, head, _ in readme_tables.values():
    if start not in marked and tuple(head) in committed_headers:
        errors.append(f"{readme}:{start + 1}: a table with the header of "
                      f"{committed_headers[tuple(head)]} but no `<!-- table: … -->` marker above it")

if errors:
    errors.sort(key=lambda e: int(e.split(":", 2)[1]))
    print("\n".join(errors))
    print(f"check_docs: {len(errors)} problem(s) in {os.path.join(root, readme)}")
    sys.exit(1)
print(f"check_docs: {checked_tables} quoted tables, {checked_rows} rows, all equal their sources")
PY

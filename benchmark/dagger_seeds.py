"""The DAgger iterations over training seeds, read from the per-seed pages that
benchmark/dagger.sh publishes (docs/results/dagger-PRESET-SCENARIO-sSEED.md).

Each seed's chain is published on its own page, so seeds trained on different days (or
machines) add up without rerunning the others. This reads every page of the prefix, takes each
model's rates from the page's first table (the report's Table 1 layout) and its per-set table,
and prints Markdown: the mean over seeds with the range, one row per iteration and seed with
its route-bootstrap intervals, and the per-set SR@25 means. A page that says which iteration
its train-route flights chose ("Selected by the train routes: iteration K") adds that seed to
the row of the chosen iterations.

A summary is made from the pages of one commit only: the commit of the newest page (by its
date line), or the one --commit names (a prefix is enough). Pages of other commits are named
as left out, with their commits, and play no part in the figures.

    python3 benchmark/dagger_seeds.py docs/results/dagger-default-default [--commit C]
"""
import glob
import re
import statistics
import sys

# The targets for the navigator alone on `default` (the paper's figures).
TARGET_IDEAL = 90.0
TARGET_DISTURBED = 67.5

CHOSEN = re.compile(r"^Selected by the train routes: iteration (\d+) ")
CHAIN = re.compile(r"^Chain wall time \(train, fly, choose\): (\d+) s \((\d+(?:\.\d+)?) min\)")
# The target for one seed's whole chain on 2 cores, minutes.
TARGET_CHAIN_MIN = 60
RATE = re.compile(r"^(\d+(?:\.\d+)?)%(?: \[(\d+(?:\.\d+)?), (\d+(?:\.\d+)?)\])?$")


def tables(path):
    """The Markdown tables of a page, each as (header cells, rows of cells)."""
    found, current = [], None
    for line in open(path, encoding="utf-8"):
        line = line.rstrip("\n")
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip("|").split("|")]
            if current is None:
                current = (cells, [])
                found.append(current)
            elif not all(set(c) <= set("-:") for c in cells):
                current[1].append(cells)
        else:
            current = None
    return found


def rate(cell, where):
    m = RATE.match(cell)
    if not m:
        sys.exit(f"{where}: {cell!r} is not a rate")
    return float(m.group(1)), (m.group(2) and (float(m.group(2)), float(m.group(3))))


def iteration(model):
    m = re.search(r"-i(\d+)$", model)
    return int(m.group(1)) if m else 0


def seed_of(path):
    return int(re.search(r"-s(\d+)\.md$", path).group(1))


def header(path, field):
    """The value of a page's `- FIELD: ...` line (the first backquoted span, if any)."""
    for line in open(path, encoding="utf-8"):
        if line.startswith(f"- {field}: "):
            value = line[len(f"- {field}: "):].strip()
            return value.split("`")[1] if value.startswith("`") else value
    sys.exit(f"{path}: no '- {field}:' line")


def page(path):
    seed = seed_of(path)
    commit = header(path, "commit")
    chosen = next((int(m.group(1)) for m in map(CHOSEN.match, open(path, encoding="utf-8")) if m), None)
    found = tables(path)
    main = next((t for t in found if t[0][:3] == ["Model", "SR@25 w/o", "SR@25 w/"]), None)
    sets = next((t for t in found if t[0][:3] == ["Model", "Set", "Flights"]), None)
    if main is None or sets is None:
        sys.exit(f"{path}: no Table 1 or per-set table")
    h = main[0]
    rows = {}
    for cells in main[1]:
        row = dict(zip(h, cells))
        if row["Model"].endswith(" on train routes"):
            continue
        where = f"{path}, {row['Model']}"
        rows[iteration(row["Model"])] = {
            "model": row["Model"],
            **{k: rate(row[k], where) for k in ("SR@25 w/o", "SR@25 w/", "SR@50 w/o", "SR@50 w/")},
            "MRD w/o": float(row["MRD w/o (m)"]),
            "sets": {},
        }
    for cells in sets[1]:
        row = dict(zip(sets[0], cells))
        i = iteration(row["Model"])
        if i in rows:
            rows[i]["sets"][row["Set"]] = rate(row["SR@25"], f"{path}, {row['Model']}, {row['Set']}")[0]
    if chosen is not None and chosen not in rows:
        sys.exit(f"{path}: iteration {chosen} is chosen but has no row")
    return seed, commit, rows, chosen


def chain_wall(path):
    """A page's chain wall time as (seconds, minutes as the page writes them), or None for a
    page that does not give it."""
    return next(((int(m.group(1)), m.group(2)) for m in map(CHAIN.match, open(path, encoding="utf-8")) if m), None)


def spread(values, digits=1, unit="%"):
    if len(values) == 1:
        return f"{values[0]:.{digits}f}{unit}"
    return f"{statistics.mean(values):.{digits}f}{unit} ({min(values):.{digits}f}-{max(values):.{digits}f})"


def with_interval(r):
    value, ci = r
    return f"{value:.1f}% [{ci[0]:.1f}, {ci[1]:.1f}]" if ci else f"{value:.1f}%"


def one_commit(every, commit, what):
    """The pages of one commit: that of the newest page (by its date line), or the one `commit`
    names (a prefix is enough). Returns the full commit, those pages and the others."""
    if not every:
        sys.exit(f"{what}: no per-seed page")
    if commit is None:
        commit = header(max(every, key=lambda p: header(p, "date")), "commit")
    paths = [p for p in every if header(p, "commit").startswith(commit)]
    if not paths:
        sys.exit(f"{what}: no page of commit {commit}")
    return header(paths[0], "commit"), paths, [p for p in every if p not in paths]


def main(prefix, commit=None):
    every = sorted(glob.glob(f"{prefix}-s*.md"), key=seed_of)
    commit, paths, left_out = one_commit(every, commit, f"{prefix}-s*.md")
    pages = [page(p) for p in paths]
    print(f"From the pages of commit `{commit}` only.", end="")
    if left_out:
        print(" Left out, made at other commits: " + ", ".join(
            f"seed {seed_of(p)} ([page]({p.split('/')[-1]}), commit `{header(p, 'commit')}`)" for p in left_out) + ".")
    else:
        print()
    chosen = [(s, rows[c]) for s, _, rows, c in pages if c is not None]
    iterations = sorted({i for _, _, rows, _ in pages for i in rows})
    print(f"{len(pages)} training seed(s): " + ", ".join(
        f"seed {s} ([page]({p.split('/')[-1]}), commit `{c}`)" for (s, c, _, _), p in zip(pages, paths)) + ".")
    print()
    print("Mean over the seeds that reached each iteration, and in brackets the range (ideal is w/o, the")
    print("disturbed sets pooled are w/). The issue's targets for the navigator alone:")
    print(f"SR@25 >= {TARGET_IDEAL:g} % ideal and >= {TARGET_DISTURBED:g} % disturbed.")
    print()
    print("| iteration | seeds | SR@25 w/o | SR@25 w/ | SR@50 w/o | SR@50 w/ | MRD w/o (m) | seeds meeting both targets |")
    print("|---|---|---|---|---|---|---|---|")
    def row(name, of):
        met = sum(r["SR@25 w/o"][0] >= TARGET_IDEAL and r["SR@25 w/"][0] >= TARGET_DISTURBED for r in of)
        cols = [spread([r[k][0] for r in of]) for k in ("SR@25 w/o", "SR@25 w/", "SR@50 w/o", "SR@50 w/")]
        print(f"| {name} | {len(of)} | " + " | ".join(cols) + f" | {spread([r['MRD w/o'] for r in of], 0, '')} | {met} of {len(of)} |")

    for i in iterations:
        row(i, [rows[i] for _, _, rows, _ in pages if i in rows])
    if chosen:
        row("chosen on the train routes", [r for _, r in chosen])
    print()
    print("Each seed's rows, with the 95 % interval of a bootstrap over test routes (from its page):")
    print()
    print("| iteration | seed | model | SR@25 w/o | SR@25 w/ | SR@50 w/o | SR@50 w/ |")
    print("|---|---|---|---|---|---|---|")
    for i in iterations:
        for s, _, rows, _ in pages:
            if i in rows:
                r = rows[i]
                cols = [with_interval(r[k]) for k in ("SR@25 w/o", "SR@25 w/", "SR@50 w/o", "SR@50 w/")]
                print(f"| {i} | {s} | {r['model']} | " + " | ".join(cols) + " |")
    if chosen:
        print()
        print("The iteration each seed's train-route flights chose: " + ", ".join(
            f"seed {s}: iteration {iteration(r['model'])}" for s, r in chosen) + ".")
    walls = [(seed_of(p), chain_wall(p)) for p in paths]
    if any(w is not None for _, w in walls):
        within = sum(w is not None and w[0] <= 60 * TARGET_CHAIN_MIN for _, w in walls)
        print()
        print("Each seed's chain wall time (train, fly, choose; from its page): " + ", ".join(
            f"seed {s}: " + (f"{w[0]} s ({w[1]} min)" if w is not None else "not given") for s, w in walls)
            + f"; {within} of {len(walls)} within the target of {TARGET_CHAIN_MIN} min.")
    print()
    names = []
    for _, _, rows, _ in pages:
        for r in rows.values():
            names += [n for n in r["sets"] if n not in names]
    print("SR@25 by set, mean over seeds (range):")
    print()
    print("| set | " + " | ".join(f"iteration {i}" for i in iterations) + " |")
    print("|---|" + "---|" * len(iterations))
    for n in names:
        cols = []
        for i in iterations:
            v = [rows[i]["sets"][n] for _, _, rows, _ in pages if i in rows and n in rows[i]["sets"]]
            cols.append(spread(v) if v else "-")
        print(f"| {n} | " + " | ".join(cols) + " |")
    if len(pages) < 3:
        print()
        print(f"Fewer than three seeds ({len(pages)}): the means above are not yet the issue's three-seed figures.")


if __name__ == "__main__":
    args = sys.argv[1:]
    if len(args) == 3 and args[1] == "--commit":
        main(args[0], args[2])
    elif len(args) == 1:
        main(args[0])
    else:
        sys.exit(__doc__)

"""The summary of issue 40's parts, read from the pages benchmark/navigator_generalize.sh
publishes: gallery-nav's scenario seeds (docs/results/navigator-generalize-gallery-nav-sS.md),
the reference models beside it (…-references-sS.md) and another year's imagery
(…-gallery-nav-nd-sS.md).

A summary is made from the pages of one commit only: the commit of the newest page (by its
date line), or the one --commit names (a prefix is enough). Pages of other commits are named
as left out and play no part in the figures. Prints Markdown.

    python3 benchmark/navigator_generalize_summary.py docs/results [--commit C]
"""
import glob
import os
import re
import statistics
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from dagger_seeds import header, one_commit, rate, seed_of, tables  # noqa: E402

# The targets: gallery-nav alone on the paper track, mean of three scenario seeds.
TARGET_IDEAL, TARGET_DISTURBED, MOONSHOT, SEEDS = 60.0, 45.0, 90.0, 3
# The angle-robust model's drop over 2015 imagery (docs/results/temporal-nd.md, w/o).
ANGLE_ROBUST_DROP = -75.8


def table_with(path, first_cell, column=None):
    """The first table of a page whose header starts with `first_cell` (and has `column`)."""
    for head, rows in tables(path):
        if head[0] == first_cell and (column is None or column in head):
            return head, rows
    sys.exit(f"{path}: no table headed {first_cell!r}" + (f" with {column!r}" if column else ""))


def markdown(head, rows):
    """A table's lines again, as tables() read it."""
    return ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)] + ["| " + " | ".join(r) + " |" for r in rows]


def main(argv):
    if not argv or argv[0].startswith("-"):
        sys.exit(__doc__)
    folder, commit = argv[0], None
    if "--commit" in argv:
        commit = argv[argv.index("--commit") + 1]
    pages = sorted(glob.glob(os.path.join(folder, "navigator-generalize-*-s*.md")))
    commit, kept, left = one_commit(pages, commit, os.path.join(folder, "navigator-generalize-*-sS.md"))
    part = lambda name: sorted((p for p in kept if re.search(rf"-{name}-s\d+\.md$", p)), key=seed_of)  # noqa: E731

    out = [f"Made from the pages of commit `{commit}` only:"]
    out += [f"- [{os.path.basename(p)}]({os.path.basename(p)})" for p in kept]
    if left:
        out.append("")
        out.append("Left out, of other commits: " + ", ".join(
            f"{os.path.basename(p)} (`{header(p, 'commit')}`)" for p in left) + ".")

    # gallery-nav over its scenario seeds.
    seeds = part("gallery-nav")
    out += ["", "## gallery-nav on `generalize`, `default` scenario, over scenario seeds", ""]
    if not seeds:
        out.append("No gallery-nav page of this commit.")
    else:
        out.append("| Seed | SR@25 w/o | SR@25 w/ | SR@50 w/o | SR@50 w/ | ms/step |")
        out.append("|---|---|---|---|---|---|")
        ideal, disturbed = [], []
        for p in seeds:
            head, rows = table_with(p, "Model", "SR@25 w/o")
            row = next(r for r in rows if r[0] == "gallery-nav")
            cell = dict(zip(head, row))
            ideal.append(rate(cell["SR@25 w/o"], p)[0])
            disturbed.append(rate(cell["SR@25 w/"], p)[0])
            out.append(f"| {seed_of(p)} | {cell['SR@25 w/o']} | {cell['SR@25 w/']} | {cell['SR@50 w/o']} | "
                       f"{cell['SR@50 w/']} | {cell['ms/step']} |")
        out.append("")
        mean_i, mean_d = statistics.mean(ideal), statistics.mean(disturbed)
        out.append(f"Mean SR@25 over {len(seeds)} seed(s): **{mean_i:.1f} % ideal** (range {min(ideal):.1f} to "
                   f"{max(ideal):.1f}), **{mean_d:.1f} % disturbed** (range {min(disturbed):.1f} to {max(disturbed):.1f}).")
        if len(seeds) < SEEDS:
            out.append(f"The targets ask for the mean of {SEEDS} seeds: {len(seeds)} flown, so they are not shown yet.")
        else:
            met = mean_i >= TARGET_IDEAL and mean_d >= TARGET_DISTURBED
            moon = mean_i >= MOONSHOT and mean_d >= MOONSHOT
            out.append(f"Targets: at least {TARGET_IDEAL:.0f} % ideal and {TARGET_DISTURBED:.0f} % disturbed: "
                       f"{'met' if met else 'not met'}; moonshot {MOONSHOT:.0f} % on both: {'met' if moon else 'not met'}.")
        # How the failed flights ended, summed over the seeds.
        endings, approach = {}, {}
        for p in seeds:
            for name, counts in ((endings, "ending"), (approach, "closest approach")):
                try:
                    _, rows = table_with(p, counts)
                except SystemExit:
                    continue
                for label, n in rows:
                    name[label] = name.get(label, 0) + int(n)
        if endings:
            out += ["", "How the flights ended, over all seeds:", "", "| ending | flights |", "|---|---|"]
            out += [f"| {k} | {v} |" for k, v in sorted(endings.items(), key=lambda kv: -kv[1])]
        if approach:
            out += ["", "Closest approach to the end of the flights that did not arrive, over all seeds:", "",
                    "| closest approach | flights |", "|---|---|"]
            out += [f"| {k} | {v} |" for k, v in approach.items()]

    # The references, each seed's page.
    for p in part("references"):
        out += ["", f"## The references beside it, scenario seed {seed_of(p)}", ""]
        head, rows = table_with(p, "Model", "SR@25 w/o")
        out += markdown(head, rows)
        out += ["", "gallery-nav minus each, paired flight by flight:", ""]
        head, rows = table_with(p, "gallery-nav minus")
        out += markdown(head, rows)
    if not part("references"):
        out += ["", "## The references", "", "No references page of this commit."]

    # Another year's imagery.
    out += ["", "## Another year's imagery (`nd`: gallery of 2010, flown over 2015)", ""]
    nd = part("gallery-nav-nd")
    if not nd:
        out.append("No nd page of this commit.")
    for p in nd:
        head, rows = table_with(p, "Set", "2015 - 2010")
        out += [f"Scenario seed {seed_of(p)}:", ""] + markdown(head, rows)
        ideal = next((r for r in rows if r[0] == "w/o"), None)
        if ideal:
            drop = float(ideal[head.index("2015 - 2010")])
            verdict = "smaller" if drop > ANGLE_ROBUST_DROP else "not smaller"
            out += ["", f"Drop on the ideal flights {drop:+.1f} points against the angle-robust model's "
                    f"{ANGLE_ROBUST_DROP:+.1f} ([temporal-nd.md](temporal-nd.md)): {verdict}."]
    print("\n".join(out))


if __name__ == "__main__":
    main(sys.argv[1:])

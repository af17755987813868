"""Fill the README's measured figures from the recorded benchmark results.

The README marks each generated region as::

    <!-- figures:NAME -->
    ...generated, do not edit by hand...
    <!-- /figures:NAME -->

and this script rewrites the text between the markers from ``benchmarks/results/*`` (and
the shipped model cards, and the result schema ``app.api.schemas.CompletionOut`` for the list
of result fields), so a figure in the README is always the recorded one, with the machine and
the date it was recorded on (each results file's ``Recorded:`` line). Run it after
a benchmark rerun::

    python scripts/readme_figures.py           # rewrite README.md
    python scripts/readme_figures.py --check   # exit 1 if README.md is not up to date

``tests/test_readme.py`` runs the check.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from collections.abc import Callable
from pathlib import Path

from shapespace.core.data.io import atomic_write_text

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "benchmarks" / "results"
README = ROOT / "README.md"
REGION = re.compile(
    r"(<!-- figures:(?P<name>[a-z0-9_:.-]+) -->\n)(?P<body>.*?)(<!-- /figures:(?P=name) -->)",
    re.S,
)
# ``<!-- figures:table:PAGE:K -->``: table K (from 1) of ``benchmarks/results/PAGE.md`` as
# recorded, with the page's Recorded line and command; for pages whose table is the figure.
PAGE_TABLE = re.compile(r"table:(?P<page>[a-z0-9_]+):(?P<k>[1-9][0-9]*)")


def _tables(text: str) -> list[list[list[str]]]:
    """Markdown tables in ``text``: each a list of rows (header first), cells stripped."""
    tables, current = [], []
    for line in text.splitlines() + [""]:
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not all(re.fullmatch(r":?-+:?", c) for c in cells):
                current.append(cells)
        elif current:
            tables.append(current)
            current = []
    return tables


def _section(text: str, heading: str) -> str:
    """The text of the ``## heading`` section (up to the next ``## ``)."""
    start = text.index(f"## {heading}")
    end = text.find("\n## ", start + 1)
    return text[start : end if end >= 0 else len(text)]


def _render(rows: list[list[str]]) -> str:
    head, *body = rows
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(r) + " |" for r in body]
    return "\n".join(lines) + "\n"


def _command(text: str) -> str:
    m = re.search(r"^Command: `(.+?)`", text, re.M)
    if not m:
        raise ValueError("no 'Command: `...`' line in the results file")
    return m.group(1).strip()


def _recorded(text: str, name: str) -> str:
    """The ``Recorded: DATE on MACHINE`` line of a results file (machine and date of the
    figures), as README text; ``ValueError`` when a rerun left it out."""
    m = re.search(r"^Recorded: (\d{4}-\d{2}-\d{2}) on (.+)$", text, re.M)
    if not m:
        raise ValueError(f"benchmarks/results/{name} lacks its 'Recorded: DATE on MACHINE' line")
    return f"Recorded {m[1]} on {m[2].split(' (date of')[0]}"


def cpd() -> str:
    text = (RESULTS / "cpd.md").read_text()
    head, *rows = _tables(text)[0]
    col = {name: i for i, name in enumerate(head)}
    out = [["pair", "M = N", "shapespace s", "pycpd s", "speed-up", "NN error shapespace / pycpd"]]
    for r in rows:
        err = r[col["NN error ss"]]
        if r[col["NN error pycpd"]] != "–":
            err += f" / {r[col['NN error pycpd']]}"
        out.append([r[col["pair"]], r[col["M"]], r[col["shapespace s"]], r[col["pycpd s"]],
                    r[col["speed-up"]], err])
    return f"{_recorded(text, 'cpd.md')}: `{_command(text)}`\n\n" + _render(out)


def _shipped_models() -> str:
    parts, params = [], set()
    for card_path in sorted((ROOT / "models").glob("*/model.json")):
        card = json.loads(card_path.read_text())
        p = card["parameters"]
        params.add((p["beta"], card["q"]))
        explained = card["variance_explained"]["total"]
        kib = sum(f.stat().st_size for f in card_path.parent.iterdir()) / 1024
        parts.append(f"{card['name']} {100 * explained:.2f} % of the variance, {kib:.0f} KiB")
    label = ", ".join(f"β = {b:g}, q = {q}" for b, q in sorted(params))
    return f"| shipped models ({label}) | {'; '.join(parts)} | a few MB | – |"


def shape_space() -> str:
    text = (RESULTS / "shape_space.md").read_text()
    head, *rows = _tables(text)[0]
    out = [["what", "measured", "goal", "for comparison (same run)"]]
    for r in rows:
        what, time, goal, peer = r[0], r[1], r[2], r[3] if len(r) > 3 else ""
        if goal in ("—", "-", ""):
            continue
        out.append([what.replace("->", "→"), time, goal, peer or "–"])
    return (f"{_recorded(text, 'shape_space.md')} (times differ by machine and load: rerun "
            f"there): `{_command(text)}`\n\n" + _render(out) + _shipped_models() + "\n")


def _partial(text: str) -> str:
    return _section(text, "1. Partial views")


def inference() -> str:
    text = (RESULTS / "inference.md").read_text()
    head, *rows = _tables(_partial(text))[0]
    keep = [i for i, h in enumerate(head) if h != "M"]
    out = [[head[i] for i in keep]] + [[r[i] for i in keep] for r in rows]
    return f"{_recorded(text, 'inference.md')}.\n\n" + _render(out)


YAW_CELL = re.compile(
    r"(?P<s>[\d.]+) \((?P<med>[\d.]+)°, (?P<n>\d+); unflagged (?P<u>[\d.]+), "
    r"failures flagged (?P<f>\d+/\d+)\)"
)


def yaw() -> str:
    """The yaw sweep, each cell as ``success (success unflagged, failures flagged)``."""
    text = (RESULTS / "inference.md").read_text()
    head, *rows = _tables(_partial(text))[1]
    out = [head]
    for r in rows:
        cells = [r[0]]
        for c in r[1:]:
            m = YAW_CELL.fullmatch(c)
            if not m:
                raise ValueError(f"unexpected yaw cell {c!r}")
            if m["f"] == "0/0" and m["s"] == m["u"]:
                cells.append(m["s"])
            else:
                cells.append(f"{m['s']} ({m['u']}, {m['f']})")
        out.append(cells)
    return _render(out)


def inference_summary() -> str:
    """CLS against CPD on partial views: error ratio, speed-up and latency, per category."""
    text = _partial((RESULTS / "inference.md").read_text())
    ratio = dict(
        re.findall(r"^- (\w+): [\d.]+x faster, CPD error / CLS error = ([\d.]+)", text, re.M)
    )
    speed = dict(re.findall(r"^- (\w+): ([\d.]+)x faster", text, re.M))
    head, *rows = _tables(text)[0]
    col = {h: i for i, h in enumerate(head)}
    p50 = {r[0]: r[col["latency p50 ms"]] for r in rows if r[col["method"]] == "CLS default"}
    cats = [c for c in ("mug", "drill") if c in ratio]
    if not cats:
        raise ValueError("no speed-up lines in inference.md")
    return (
        "CLS completes partial views with "
        + " and ".join(f"{float(ratio[c]):.0f}× ({c})" for c in cats)
        + " lower error than CPD and is **"
        + " / ".join(f"{speed[c]}×" for c in cats)
        + " faster** (p50 "
        + " / ".join(p50[c] for c in cats)
        + " ms; goal ≤ 100 ms and ≥ 10×).\n"
    )


def completion_fields() -> str:
    """The result fields of a completion, from the one schema (``CompletionOut``)."""
    from shapespace.app.api.schemas import CompletionOut

    rows = [["field", "in", "meaning"]]
    for name, f in CompletionOut.model_fields.items():
        where = "every answer" if f.is_required() else "where it applies"
        text = " ".join(str(f.description or "").split()).replace("|", "/")
        rows.append([f"`{name}`", where, text])
    return _render(rows)


def _depth_rows(name: str) -> list[dict[str, str]]:
    import csv

    with open(RESULTS / name, newline="") as fh:
        return list(csv.DictReader(fh))


def _wrong(r: dict[str, str]) -> bool:
    """The benchmark's definition: a failed fit, or > 15° or surface RMS > 10 mm off."""
    return bool(r["error"]) or float(r["rot_deg"] or "inf") > 15 or float(r["rms_mm"] or "inf") > 10


def verdict() -> str:
    """What ``ambiguous`` without ``suspect`` was on the calibration frames, counted from the
    per-fit rows of ``bench_depth.py`` (``depth.csv``: seed 1000, ``depth_seed3000.csv``)."""
    parts = []
    for csv_name, md, label in (("depth.csv", "depth.md", "seed 1000"),
                                ("depth_seed3000.csv", "depth_seed3000.md", "seed 3000")):
        rows = _depth_rows(csv_name)
        right = [r for r in rows if not _wrong(r)]
        amb_only = [r for r in rows if r["ambiguous"] == "True" and r["suspect"] == "False"]
        alarms = sum(r["suspect"] == "True" for r in right)
        alarms_if = sum(r["suspect"] == "True" or r["ambiguous"] == "True" for r in right)
        gaps = [float(r["energy_gap"]) for r in amb_only]
        span = f", gaps {min(gaps):.2f}–{max(gaps):.2f}" if gaps else ""
        parts.append(
            f"{label} ({_recorded((RESULTS / md).read_text(), md)}): "
            f"{len(amb_only)} of {len(rows)} fits ambiguous but not suspect{span}, "
            f"{sum(_wrong(r) for r in amb_only)} of them wrong; flagging them would raise the "
            f"false alarms from {alarms} to {alarms_if} of the {len(right)} right fits "
            f"({100 * alarms / len(right):.0f} → {100 * alarms_if / len(right):.0f} %)")
    return ("Counted from the per-fit rows of `python benchmarks/bench_depth.py [--seed 3000]` "
            "(`benchmarks/results/depth*.csv`) by `scripts/readme_figures.py`: "
            + "; ".join(parts) + ".\n")


def _all_row(text: str) -> dict[str, str]:
    head, *rows = _tables(text)[0]
    return dict(zip(head, next(r for r in rows if r[0] == "all"), strict=True))


def _latency(text: str) -> tuple[str, str, str, str]:
    m = re.search(r"p50 (\d+) ms, p95 (\d+) ms \(segmentation.*?without the free-space yaw "
                  r"sweep, timed in the same run: p50 (\d+) ms, p95 (\d+) ms", text, re.S)
    if not m:
        raise ValueError("no latency line in a depth results page")
    return m[1], m[2], m[3], m[4]


def depth() -> str:
    """The depth-frame table: wrong fits, flag rates and latency on both seeds."""
    rows = [["frames", "wrong fits", "flagged of the wrong", "flagged of the right",
             "depth → grasps p50 / p95"]]
    for md, label in (("depth.md", "seed 1000 (thresholds chosen here)"),
                      ("depth_seed3000.md", "seed 3000 (held out)")):
        text = (RESULTS / md).read_text()
        a = _all_row(text)
        p50, p95, b50, b95 = _latency(text)
        rows.append([f"{label}, {_recorded(text, md)}", f"{a['wrong']} of {a['fits']}",
                     a["flag hits (wrong)"], a["false alarms (right)"],
                     f"{p50} / {p95} ms (no sweep, same run: {b50} / {b95})"])
    return _render(rows)


def _value_table(name: str) -> dict[str, str]:
    """The ``| measure | value |`` rows of a results page, by their first cell."""
    text = (RESULTS / name).read_text()
    return {r[0]: r[1] for r in _tables(text)[0][1:]}


def load() -> str:
    text = (RESULTS / "load.md").read_text()
    v = _value_table("load.md")
    ok, err = v["successful / errors"].split(" / ")
    lat = v["latency p50 / p95 / p99 / max"].replace(" ms", "").split(" / ")
    health = v["GET /health during load p50 / p99 / max (n)"].split(" / ")
    clients, calls = v["clients / calls"].split(" / ")
    return (
        f"{_recorded(text, 'load.md')}: `flock /tmp/shapespace-heavy.lock python "
        f"benchmarks/bench_load.py` — {clients} concurrent clients, {calls} "
        f"`complete` calls on generated partial views against a real `shapespace serve`: "
        f"{ok} succeeded, {err} errors, {v['throughput (server)']} "
        f"({v['throughput ratio server / direct sequential']} a sequential in-process loop), "
        f"latency p50 / p95 / p99 {' / '.join(lat[:3])} ms (queueing behind 2 fit workers; fit "
        f"time in the worker p50 {v['fit time in worker p50 / p95'].split(' / ')[0]} ms), "
        f"`/health` p99 {health[1]} ms during the load, peak RSS "
        f"{v['peak RSS server + 2 fit workers']} server + workers.\n")


def soak() -> str:
    text = (RESULTS / "soak.md").read_text()
    head, *rows = _tables(text)[0]
    v = {r[0]: r[1] for r in rows}
    good, failed = v["good requests"], v["good requests failed"]
    attacks = len(_tables(text)[1]) - 1
    rss = v["server RSS cold / start (after warm-up) / peak / end (MiB)"].split(" / ")
    growth = 100 * (float(rss[3]) - float(rss[1])) / float(rss[1])
    out = [["figure", "measured", "goal"],
           ["good requests failed", f"{failed} of {int(good):,}", "0"],
           [f"attacks sent ({attacks} kinds)", v["attacks sent"], "—"],
           ["`/health` p50 / p99 / max, probe in a process of its own",
            v["/health p50 / p99 / max (ms), probe process of its own"] + " ms", "p99 ≤ 100 ms"],
           ["the same, probe thread inside the load generator",
            v["/health p50 / p99 / max (ms), probe thread inside the load generator"] + " ms",
            "—"],
           ["server RSS cold / after warm-up / peak / end",
            f"{' / '.join(rss)} MiB ({growth:+.1f} %)", "end within 20 % of start"]]
    return f"{_recorded(text, 'soak.md')}: `{_command(text)}`\n\n" + _render(out)


TRIAL_METHODS = (("cls", "CLS"), ("cls-prior", "CLS, orientation prior"),
                 ("truth", "ground truth"), ("rigid", "rigid pose only"), ("cpd", "CPD"),
                 ("cls-full", "CLS, full view"))


def trials() -> str:
    """Success rates of the grasp trials on partial views, objects that fall over by
    themselves left out (the goals' rule), from the per-trial rows ``trials.csv``."""
    import csv

    text = (RESULTS / "trials.md").read_text()
    with open(RESULTS / "trials.csv", newline="") as fh:
        rows = [r for r in csv.DictReader(fh) if r["stands"] == "1"]
    methods = [(m, label) for m, label in TRIAL_METHODS if any(r["method"] == m for r in rows)]
    out = [["grasp"] + [label for _, label in methods]]
    for model, grasp in sorted({(r["model"], r["grasp"]) for r in rows}, key=lambda k: k):
        sel = [r for r in rows if (r["model"], r["grasp"]) == (model, grasp)]
        objects = sorted({r["instance"] for r in sel})
        cells = [f"{model} {grasp} ({len(objects)} objects)"]
        for m, _ in methods:
            got = [int(r["success"]) for r in sel if r["method"] == m]
            cells.append(f"{sum(got) / len(got):.2f} ({sum(got)}/{len(got)})" if got else "–")
        out.append(cells)
    return f"{_recorded(text, 'trials.md')}:\n\n" + _render(out)


def trials_time() -> str:
    """How long a trial takes, from the per-trial timings ``trials_timings.csv``."""
    import csv

    text = (RESULTS / "trials.md").read_text()
    with open(RESULTS / "trials_timings.csv", newline="") as fh:
        sim = [float(r["sim_seconds"]) for r in csv.DictReader(fh)]
    m = re.search(r"(\d+) trials in (\d+) s on (\d+) worker", text)
    if not m:
        raise ValueError("trials.md lacks its 'N trials in S s on W worker(s)' line")
    return (f"A trial takes {sum(sim) / len(sim):.2f} s of simulation on average (max "
            f"{max(sim):.2f} s; goal ≤ 2 s); the {m[1]} trials took {m[2]} s on {m[3]} "
            f"workers ({_recorded(text, 'trials.md')}).\n")


def viewer_speed() -> str:
    """Slider release → shape on screen, from ``bench_viewer.py``'s page."""
    text = (RESULTS / "viewer_speed.md").read_text()
    head, *rows = _tables(text)[0]
    parts = [f"{r[0]} (M = {r[1]}): on screen p50 {r[2]} ms, p95 {r[3]} ms; server side "
             f"**p50 {r[4]} ms**, p95 {r[5]} ms" for r in rows]
    return (f"{_recorded(text, 'viewer_speed.md')}, `{_command(text)}`: "
            + "; ".join(parts) + " (goal: server side p50 ≤ 5 ms).\n")


EVALUATION = ROOT / "docs" / "evaluation"


def _evaluation(name: str) -> tuple[str, dict, dict]:
    """A recorded evaluation summary: its text, the headline means by (view, condition) and
    the over-all means by (view, method), both as ``{key: {method: mean}}``."""
    text = (EVALUATION / f"{name}.md").read_text()
    head, *rows = _tables(_section(text, "Headline"))[0]
    headline = {(r[0], r[1]): {h: r[i].split(" [")[0] for i, h in enumerate(head)} for r in rows}
    head, *rows = _tables(_section(text, "Over all conditions"))[0]
    overall = {(r[0], r[1]): r[head.index("mean error")] for r in rows}
    return text, headline, overall


def paper() -> str:
    """CLS against CPD, the paper's metric, from the recorded ``docs/evaluation`` summaries."""
    out = [["", "CLS", "CPD", "CLS / CPD"]]
    dates = set()

    def row(label: str, cls: str, cpd: str) -> None:
        ratio = float(cls) / float(cpd)
        cell = f"{ratio:.2g}" if ratio >= 1 else f"**{ratio:.2g}**"
        out.append([label, cls, cpd, cell])

    for name, label, views in (("mug", "mug", ("full", "partial")),
                               ("drill", "drill", ("full", "partial")),
                               ("ycb_mug", "YCB mug scan", ("full",))):
        text, headline, overall = _evaluation(name)
        dates.add(_recorded(text, f"../../docs/evaluation/{name}.md"))
        row(f"{label}, full view, clean", headline[("full", "clean")]["cls"],
            headline[("full", "clean")]["cpd"])
        if "partial" in views:
            row(f"{label}, partial views, clean", headline[("partial", "clean")]["cls"],
                headline[("partial", "clean")]["cpd"])
        row(f"{label}, partial views, all conditions", overall[("partial", "cls")],
            overall[("partial", "cpd")])
    return "; ".join(sorted(dates)) + " (`docs/evaluation/`):\n\n" + _render(out)


def paper_grasps() -> str:
    """Median final grasp pose and seconds per fit, CLS against CPD, partial views."""
    parts, speed = [], []
    for name in ("mug", "drill"):
        text = (EVALUATION / f"{name}.md").read_text()
        head, *rows = _tables(_section(text, "Over all conditions"))[0]
        by = {(r[0], r[1]): dict(zip(head, r, strict=True)) for r in rows}
        cls, cpd = by[("partial", "cls")], by[("partial", "cpd")]
        key = "final pose, median (mm / °)"
        parts.append(f"CLS {cls[key].replace(' / ', ' mm / ')}° against CPD's "
                     f"{cpd[key].replace(' / ', ' mm / ')}° ({name}s)")
        speed.append(f"{float(cls['s/fit (mean)']):.2f} s per fit against CPD's "
                     f"{float(cpd['s/fit (mean)']):.2f} s ({name}s)")
    return ("Grasps on partial views, median final grasp pose over all conditions: "
            + "; ".join(parts) + ". CLS runs at " + ", ".join(speed) + ".\n")


def _cold_start(text: str) -> str:
    m = re.search(r"^CLI cold start .*$", text, re.M)
    if not m:
        raise ValueError("no 'CLI cold start' line in a CPD results page")
    return m[0]


def cpd_bcpd() -> str:
    """The full CPD table (BCPD -A, threads, the CLI) and the CLI's cold start."""
    text = (RESULTS / "cpd.md").read_text()
    return (f"{_recorded(text, 'cpd.md')}: `{_command(text)}`\n\n"
            + _render(_tables(text)[0]) + "\n" + _cold_start(text) + "\n")


def cpd_small() -> str:
    """The smaller rerun (after the CLI began importing only the subcommand it runs)."""
    text = (RESULTS / "cpd_small.md").read_text()
    head, *rows = _tables(text)[0]
    col = {h: i for i, h in enumerate(head)}
    parts = [f"{r[col['M']]} points: CLI wall {r[col['CLI wall s']]} s against BCPD -A "
             f"{r[col['BCPD -A s']]} s ({r[col['CLI / BCPD (1 thread)']]}×), in process "
             f"{r[col['shapespace s']]} s, 2 threads {r[col['shapespace 2 threads s']]} s, NN "
             f"error {r[col['NN error ss']]} (BCPD {r[col['NN error BCPD']]})" for r in rows]
    return (f"{_recorded(text, 'cpd_small.md')}: `{_command(text)}` — "
            + "; ".join(parts) + ". " + _cold_start(text) + "\n")


ALIGN_ROTATION = re.compile(r"^- over all (\d+) scrambles: rotation error, instances not "
                            r"symmetric about up: max (\S+)° .*?up error \(from the files' "
                            r"\+z\) max (\S+)°; found symmetric about up: (\d+ of \d+)", re.M)
ALIGN_ERROR = re.compile(r"^- completion error: aligned-by-hand model ([\d.]+) mm .*?; scrambled "
                         r"\+ align ([\d., ]+) mm: .*?\*\*mean ([\d.]+)×, worst ([\d.]+)×\*\*",
                         re.M)


def align() -> str:
    """Folder alignment: per set, rotation/up error and the completion-error ratios over the
    scrambles (mean and worst)."""
    text = (RESULTS / "align.md").read_text()
    parts = []
    for sec in re.split(r"^## ", text, flags=re.M)[1:]:
        title = sec.splitlines()[0].split(" (")[0]
        rot, err = ALIGN_ROTATION.search(sec), ALIGN_ERROR.search(sec)
        if not (rot and err):
            raise ValueError(f"align.md: section {title!r} lacks its rotation or error line")
        turn = (f"rotation error at most {rot[2]}°, " if rot[2] != "nan"
                else f"no handle ({rot[4]} found symmetric about up), ")
        parts.append(f"{title} ({rot[1]} scrambles): {turn}up error from the files' +z at most "
                     f"{rot[3]}°, completion error {err[2]} mm scrambled + aligned against "
                     f"{err[1]} mm as made (**mean {err[3]}×, worst {err[4]}×**)")
    command = re.search(r"^`(OPENBLAS_NUM_THREADS=1 flock [^`]*bench_align\.py[^`]*)`$", text,
                        re.M)
    if not command:
        raise ValueError("align.md lacks its command line")
    return (f"{_recorded(text, 'align.md')}, `{command[1]}`: " + "; ".join(parts)
            + " (goal ≤ 1.15×).\n")


GENERATORS: dict[str, Callable[[], str]] = {
    "completion-fields": completion_fields,
    "verdict": verdict,
    "cpd": cpd,
    "shape-space": shape_space,
    "inference": inference,
    "yaw": yaw,
    "inference-summary": inference_summary,
    "depth": depth,
    "load": load,
    "soak": soak,
    "trials": trials,
    "trials-time": trials_time,
    "viewer-speed": viewer_speed,
    "paper": paper,
    "paper-grasps": paper_grasps,
    "cpd-bcpd": cpd_bcpd,
    "cpd-small": cpd_small,
    "align": align,
}


def page_table(page: str, k: int) -> str:
    """Table ``k`` (from 1) of a results page, as recorded, with its Recorded line and the
    command that wrote it (when the page names one)."""
    name = f"{page}.md"
    text = (RESULTS / name).read_text()
    tables = _tables(text)
    if not 1 <= k <= len(tables):
        raise ValueError(f"benchmarks/results/{name} has {len(tables)} tables, not {k}")
    try:
        command = f": `{_command(text)}`"
    except ValueError:
        command = ""
    return f"{_recorded(text, name)}{command}\n\n" + _render(tables[k - 1])


def fill(readme: str) -> str:
    """``readme`` with every marked region regenerated; KeyError for an unknown region."""
    seen = set()

    def one(m: re.Match) -> str:
        name = m["name"]
        seen.add(name)
        table = PAGE_TABLE.fullmatch(name)
        if table:
            return m.group(1) + page_table(table["page"], int(table["k"])) + m.group(4)
        return m.group(1) + GENERATORS[name]() + m.group(4)

    out = REGION.sub(one, readme)
    missing = set(GENERATORS) - seen
    if missing:
        raise KeyError(f"README.md lacks the regions {sorted(missing)}")
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--check", action="store_true", help="exit 1 if README.md is stale")
    args = parser.parse_args(argv)
    old = README.read_text()
    new = fill(old)
    if args.check:
        if new != old:
            print("README.md figures are stale: run python scripts/readme_figures.py",
                  file=sys.stderr)
            return 1
        return 0
    if new != old:
        atomic_write_text(README, new)
        print("README.md: figures updated")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""bench/results.json as the Markdown tables of docs/benchmarks.md.

``python -m bench.report [RESULTS.json]`` prints, for each section it knows
(``pipeline_latency``, ``frame_shm``, ``growth``), a heading with the date, the
commit and the machine (nproc, CPU model, load average), and the table of its
figures; docs/benchmarks.md carries what it printed for a dated run.
"""

from __future__ import annotations

import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bench import results


def _f(x: Any, digits: int = 2) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def _heading(title: str, section: dict[str, Any]) -> list[str]:
    m, c = section["machine"], section["commit"]
    sha = (c.get("sha") or "?")[:7] + (" (with uncommitted changes)" if c.get("dirty") else "")
    load = ", ".join(f"{x:.1f}" for x in m["load_average"])
    return [f"### {title}: {section['measured_at'][:16].replace('T', ' ')} UTC, at {sha}", "",
            f"{m['nproc']} CPUs ({m['cpu_model']}), load average {load} (1, 5, 15 min) when written; "
            f"zenoh {m.get('zenoh')}, Python {m.get('python')}.", ""]


def pipeline_latency(section: dict[str, Any]) -> list[str]:
    lines = _heading("Frame stamp to CurrentCommand: ours, dora-rs, bare zenoh", section)
    lines += ["| config | fps | wrench Hz | chain | n | published p50 / p99 ms | received p50 / p99 ms | "
              "CPU ms/frame | ours/peer p50 | ours/peer p99 |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for row in section["figures"]["rows"]:
        head = f"| {row['config']} | {row['fps']:g} | {row['wrench_hz']:g} |"
        ours = row["ours"]
        lines.append(f"{head} ours | {ours['n']} | {_f(ours['published_p50_ms'])} / {_f(ours['published_p99_ms'])} | "
                     f"{_f(ours['received_p50_ms'])} / {_f(ours['received_p99_ms'])} | "
                     f"{_f(ours['cpu_per_frame_ms'])} | | |")
        dora = row.get("dora")
        if dora:
            lines.append(f"{head} dora-rs 1.1 | {dora['n']} | {_f(dora['published_p50_ms'])} / "
                         f"{_f(dora['published_p99_ms'])} | {_f(dora['received_p50_ms'])} / "
                         f"{_f(dora['received_p99_ms'])} | {_f(dora['cpu_per_frame_ms'])} | "
                         f"{_f(row['ours_over_dora_p50'])}x | {_f(row['ours_over_dora_p99'])}x |")
        bare = row["bare"]
        lines.append(f"{head} bare zenoh 76.8 kB | {bare['n']} | {_f(bare['p50_ms'])} / {_f(bare['p99_ms'])} | | | "
                     f"{_f(row['ours_over_bare_p50'], 1)}x | {_f(row['ours_over_bare_p99'], 1)}x |")
    lines += ["", "Share of one core per process over the steady state:", "",
              "| config | fps | wrench Hz | chain | processes (cores) |", "| --- | --- | --- | --- | --- |"]
    for row in section["figures"]["rows"]:
        for chain in ("ours", "dora"):
            if chain in row:
                cores = sorted(row[chain]["cpu_cores_by_process"].items(), key=lambda kv: -kv[1])
                shares = ", ".join(f"{k} {v:.2f}" for k, v in cores)
                lines.append(f"| {row['config']} | {row['fps']:g} | {row['wrench_hz']:g} | {chain} | {shares} |")
    return lines


def frame_shm(section: dict[str, Any]) -> list[str]:
    lines = _heading("Frames through shared memory against TCP", section)
    lines += ["| size | route | mode | p50 ms | p99 ms | /tcp p50 | /tcp p99 | as shm | CPU ms/frame | lost |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in section["figures"]["rows"]:
        lines.append(f"| {r['width']}x{r['height']} | {r.get('route', 'peer')} | {r['mode']} | {_f(r['p50_ms'], 3)} | "
                     f"{_f(r['p99_ms'], 3)} | {_f(r.get('over_tcp_p50'))}x | {_f(r.get('over_tcp_p99'))}x | "
                     f"{100 * r['shm_share']:.0f} % | {_f(r['cpu_per_frame_ms'])} | {r['lost']} |")
    return lines


def growth(section: dict[str, Any]) -> list[str]:
    lines = _heading("The estimator's growth with pixels", section)
    fig = section["figures"]
    lines += ["| size | analysis median / p99 ms (CPU time median) | estimator CPU ms/frame at 30 fps | one frame more, CPU ms | "
              "highest rate kept, fps |", "| --- | --- | --- | --- | --- |"]
    for s in fig["sizes"]:
        lines.append(f"| {s['width']}x{s['height']} | {_f(s['analysis_median_ms'], 3)} / {_f(s['analysis_p99_ms'], 3)} "
                     f"({_f(s.get('analysis_cpu_median_ms'), 3)}) | "
                     f"{_f(s['steps'][0].get('estimator_cpu_per_frame_ms'))} | "
                     f"{_f(s.get('marginal_cpu_per_frame_ms'))} | {s['highest_kept_hz']} |")
    lines += ["", "Each step (rate: answered/sent, estimate p50 / p90 ms, kept):", ""]
    for s in fig["sizes"]:
        steps = "; ".join(f"{r['rate_hz']:g}: {r['answered']}/{r['sent']}, {_f(r['estimate_p50_ms'])} / "
                          f"{_f(r['estimate_p90_ms'])}{'' if r['kept'] else ', NOT kept'}" for r in s["steps"])
        lines.append(f"- {s['width']}x{s['height']}: {steps}")
    lines += ["", "| sizes | analysis k (CPU time k) | estimator CPU k (at 30 fps) | one frame more k |",
              "| --- | --- | --- | --- |"]
    for label, g in fig["growth"].items():
        lines.append(f"| {label} | {_f(g['analysis_exponent'])} ({_f(g.get('analysis_cpu_exponent'))}) | "
                     f"{_f(g['cpu_exponent'])} | "
                     f"{_f(g.get('marginal_cpu_exponent'))} |")
    return lines


SECTIONS: dict[str, Callable[[dict[str, Any]], list[str]]] = {
    "pipeline_latency": pipeline_latency, "frame_shm": frame_shm, "growth": growth}


def markdown(data: dict[str, Any]) -> str:
    """The tables of every known section in ``data`` (a loaded results file)."""
    out: list[str] = []
    for name, render in SECTIONS.items():
        if name in data:
            out += [*render(data[name]), ""]
    return "\n".join(out)


if __name__ == "__main__":
    print(markdown(results.load(Path(sys.argv[1]) if len(sys.argv) > 1 else None)))

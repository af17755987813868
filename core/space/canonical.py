"""Choosing the canonical instance: the one whose registrations explain all the others best.

A reduced pass (few points, few CPD iterations) ranks the candidates; the shortlist search
(O(n^1.5) runs) finds the full search's winner whenever it is shortlisted.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from concurrent.futures import Executor
from dataclasses import dataclass
from typing import Any

import numpy as np
from shapespace.core.executors import run_keyed
from shapespace.core.space.params import TrainParams, worker_count
from shapespace.core.space.registrations import energy_row, reduce_cloud, rms_frame


@dataclass(frozen=True)
class CanonicalSelection:
    """What :func:`choose_canonical` found.

    ``energy``: total reconstruction energy over all the others, for every candidate that got
    the full search (all of them with ``search="full"``, the shortlist otherwise).
    ``sample_energy``: mean energy over the target sample, for every candidate (shortlist
    search only). ``registrations``: reduced CPD runs it took.
    """

    winner: str
    energy: Mapping[str, float]
    search: str  # "full" | "shortlist"
    sample_energy: Mapping[str, float]
    targets: tuple[str, ...]
    shortlist: tuple[str, ...]
    registrations: int


def shortlist_sizes(n: int, params: TrainParams) -> tuple[int, int]:
    """``(targets s, shortlist k)`` of the shortlist search for ``n`` instances.

    Defaults ``s = max(8, ceil(2 sqrt n))``, ``k = max(3, ceil(sqrt n))`` (each at most what
    there is): about ``n s + k n`` = O(n^1.5) runs instead of n(n-1).
    """
    root = math.sqrt(n)
    s = params.shortlist_targets or max(8, math.ceil(2 * root))
    k = params.shortlist_size or max(3, math.ceil(root))
    return min(s, n - 1), min(k, n)


def _selection_clouds(
    clouds: Mapping[str, np.ndarray], params: TrainParams
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Candidates (``selection_points``) and targets (x ``instance_points``) in one shared
    frame (mean centroid and mean RMS radius of all instances), so energies compare."""
    names = sorted(clouds)
    n_small = min(params.selection_points, params.points)
    frames = [rms_frame(clouds[k]) for k in names]
    center = np.mean([c for c, _ in frames], axis=0)
    scale = float(np.mean([s for _, s in frames]))
    small = {k: reduce_cloud((clouds[k] - center) / scale, n_small) for k in names}
    big = {
        k: reduce_cloud((clouds[k] - center) / scale, int(params.instance_points * n_small))
        for k in names
    }
    return small, big


def choose_canonical(
    clouds: Mapping[str, np.ndarray],
    params: TrainParams,
    *,
    progress: bool = True,
    executor: Executor | None = None,
) -> CanonicalSelection:
    """The instance with the lowest total reconstruction energy over all the others.

    A reduced pass (``selection_points`` points per candidate, ``selection_iterations`` CPD
    iterations). Energy of a pair: mean squared distance from the target points to the
    deformed candidate. ``params.selection``:

    - ``"full"``: all n(n-1) ordered pairs.
    - ``"shortlist"`` (default): every candidate against a fixed random sample of ``s``
      targets; the ``k`` lowest mean energies make the shortlist, whose members then get
      their remaining pairs. The winner is the lowest *total* among the shortlist, computed
      from exactly the pairs the full search would run, so it is the full search's winner
      whenever that is shortlisted. Falls back to "full" when that is not more runs.
    """
    names = sorted(clouds)
    n = len(names)
    small, big = _selection_clouds(clouds, params)
    s, k = shortlist_sizes(n, params)

    def energies(pairs: list[tuple[str, str]], desc: str) -> dict[tuple[str, str], float]:
        # one task per candidate (its targets in a row): reduced runs take ~35 ms, too short
        # for a cluster's per-task cost (measured: 2x slower per run on Dask one by one)
        rows: dict[str, list[str]] = {}
        for a, b in pairs:
            rows.setdefault(a, []).append(b)
        jobs = {
            a: (small[a], tuple(big[b] for b in bs), params.beta, params.lam, params.w,
                params.selection_iterations, params.tolerance, params.method)
            for a, bs in rows.items()
        }
        res = run_keyed(energy_row, jobs, executor=executor, scheduler=params.scheduler,
                        workers=worker_count(params), desc=desc, unit="candidate",
                        progress=progress)
        return {(a, b): e for a, bs in rows.items() for b, e in zip(bs, res[a], strict=True)}

    everything = [(a, b) for a in names for b in names if a != b]
    # shortlist cost: the sample pairs, then the shortlist's remaining pairs
    shortlist_cost = n * s + k * (n - 1 - s)
    if params.selection == "full" or shortlist_cost >= len(everything):
        err = energies(everything, "canonical selection")
        total = {a: math.fsum(err[(a, b)] for b in names if b != a) for a in names}
        winner = min(names, key=lambda c: (total[c], c))
        return CanonicalSelection(winner, total, "full", {}, tuple(names), tuple(names),
                                  len(everything))
    # A fixed seed (not params.seed, which only starts the PCA-EM): the same sample every run.
    order = np.random.default_rng(0).permutation(n)
    targets = [names[i] for i in sorted(order[: s + 1])]  # one spare for the self pair
    sample = {a: [b for b in targets if b != a][:s] for a in names}
    err = energies([(a, b) for a in names for b in sample[a]], "canonical shortlist")
    mean = {a: math.fsum(err[(a, b)] for b in sample[a]) / s for a in names}
    shortlist = sorted(names, key=lambda c: (mean[c], c))[:k]
    rest = [(a, b) for a in shortlist for b in names if b != a and (a, b) not in err]
    err.update(energies(rest, f"canonical selection ({k} candidates)"))
    total = {a: math.fsum(err[(a, b)] for b in names if b != a) for a in shortlist}
    winner = min(shortlist, key=lambda c: (total[c], c))
    return CanonicalSelection(winner, total, "shortlist", mean, tuple(targets),
                              tuple(shortlist), len(err))


def select_canonical(
    clouds: Mapping[str, np.ndarray],
    params: TrainParams,
    *,
    progress: bool = True,
    executor: Executor | None = None,
) -> tuple[str, dict[str, float]]:
    """The winner of :func:`choose_canonical` and the total energy of each fully searched
    candidate (every instance with ``params.selection="full"``)."""
    sel = choose_canonical(clouds, params, progress=progress, executor=executor)
    return sel.winner, dict(sel.energy)


def selection_card(sel: CanonicalSelection, params: TrainParams) -> dict[str, Any]:
    """The card's ``canonical_selection`` record of an automatic choice."""
    ranked = sorted(sel.energy, key=lambda k: (sel.energy[k], k))
    runner = ranked[1] if len(ranked) > 1 else None
    margin = sel.energy[runner] - sel.energy[sel.winner] if runner else 0.0
    out: dict[str, Any] = {
        "method": "auto",
        "search": sel.search,
        "points": min(params.selection_points, params.points),
        "iterations": params.selection_iterations,
        "registrations": sel.registrations,
        "energies": {k: sel.energy[k] for k in ranked},
        "runner_up": runner,
        "margin": margin,
        "relative_margin": margin / sel.energy[runner] if runner and sel.energy[runner] > 0
        else 0.0,
    }
    if sel.search == "shortlist":
        out["shortlist"] = list(sel.shortlist)
        out["targets"] = list(sel.targets)
        out["sample_energies"] = dict(sel.sample_energy)
    return out


def selection_message(sel: Mapping[str, Any]) -> str:
    winner = next(iter(sel["energies"]))
    runner = sel["runner_up"]
    e = sel["energies"]
    rival = (f"runner-up {runner} {e[runner]:.4g}, margin {sel['margin']:.3g} = "
             f"{100 * sel['relative_margin']:.1f}%" if runner else "no runner-up")
    return (
        f"canonical: {winner} (total energy {e[winner]:.4g}; {rival}; selection pass at "
        f"{sel['points']} points, {sel['iterations']} iterations, {sel['search']} search: "
        f"{sel['registrations']} registrations)"
    )

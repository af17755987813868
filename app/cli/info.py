"""``shapespace info MODEL [--json]``: print a model's card, and which copy of it was loaded
(``source``: shipped | user, and its ``folder``; a user copy hides the shipped model of its
name, ``shapespace models reset NAME`` drops it)."""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("info", help="print a model's card (q, variance, instances, ...)")
    p.add_argument("model", metavar="MODEL", help="model folder or shipped model name")
    p.add_argument("--json", action="store_true", help="print the card as JSON")
    p.set_defaults(func=run)


def format_card(card: dict, grasps: int, source: str | None = None,
                folder: str | None = None) -> str:
    """A human-readable summary of a model card (with the copy it came from, when given)."""
    ve = card.get("variance_explained", {})
    per = ve.get("per_component", [])
    params = card.get("parameters", {})
    norm = card.get("normalisation", {})
    lines = [
        f"model         {card.get('name')}  (category {card.get('category')})",
        f"canonical     {card.get('canonical_instance')}  ({card.get('points')} points)",
        f"instances     {len(card.get('instances', []))}: {', '.join(card.get('instances', []))}",
        f"components    q = {card.get('q')}, variance explained "
        f"{100 * float(ve.get('total', 0.0)):.2f}%",
        "  per comp.   " + " ".join(f"{100 * float(v):.1f}%" for v in per),
        f"parameters    beta={params.get('beta')} lam={params.get('lam')} w={params.get('w')} "
        f"points={params.get('points')} variance={params.get('variance')} "
        f"components={params.get('components')}",
        f"units         {card.get('units')}; normalisation center="
        f"{[round(float(v), 6) for v in norm.get('center', [])]} scale="
        f"{float(norm.get('scale', float('nan'))):.6g}",
        f"grasps        {grasps}",
        "surface       " + (f"closed canonical mesh, {surf['vertices']} vertices, "
                            f"{surf['faces']} faces ({surf.get('source')})"
                            if isinstance(surf := card.get("surface"), dict)
                            else "none: points only (trained from clouds, or format 1)"),
        f"created       {card.get('created')}  (shapespace {card.get('software_version')}, "
        f"format {card.get('format_version')})",
    ]
    if source is not None:
        lines.insert(1, f"copy          {source}: {folder}")
    sel = card.get("canonical_selection", {})
    if sel.get("method") == "auto":
        lines.append(
            f"selection     auto; runner-up {sel.get('runner_up')}, margin "
            f"{100 * float(sel.get('relative_margin', 0.0)):.1f}%"
        )
    for key in ("training", "seeds"):
        if key in card:
            lines.append(f"{key:<13} {card[key]}")
    return "\n".join(lines)


def run(args: argparse.Namespace) -> int:
    import json

    from shapespace.app.cli import resolve_model
    from shapespace.app.service.user_data import source_of
    from shapespace.core.space import load_model

    folder = resolve_model(args.model)
    model = load_model(folder)
    card = dict(model.card)
    source, where = source_of(folder), str(folder.resolve())
    if args.json:
        print(json.dumps({"source": source, "folder": where, **card}, indent=2))
    else:
        print(format_card(card, len(model.grasps), source, where))
    return 0

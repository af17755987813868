"""``shapespace info MODEL [--json]``: print a model's card."""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("info", help="print a model's card (q, variance, instances, ...)")
    p.add_argument("model", metavar="MODEL", help="model folder or shipped model name")
    p.add_argument("--json", action="store_true", help="print the card as JSON")
    p.set_defaults(func=run)


def format_card(card: dict, grasps: int) -> str:
    """A human-readable summary of a model card."""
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
    from shapespace.core.space import load_model

    model = load_model(resolve_model(args.model))
    card = dict(model.card)
    if args.json:
        print(json.dumps(card, indent=2))
    else:
        print(format_card(card, len(model.grasps)))
    return 0

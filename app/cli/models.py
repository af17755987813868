"""``shapespace models list|reset``: the models a name resolves to, and which copy.

A model's name resolves to the user's copy first (the user's models folder: ``--models
DIR``, else ``$SHAPESPACE_MODELS``, else the platform's user data folder), then to the shipped
one. Saving grasps of a shipped model (the viewer, ``PUT /models/{name}/grasps``) makes a user
copy that is used from then on; ``reset NAME`` drops it, and the shipped model is used again.
Both go through ``app.service.user_data`` (the one place that knows these folders).
"""

from __future__ import annotations

import argparse


def add_parser(subparsers) -> None:
    p = subparsers.add_parser(
        "models", help="list the models and which copy each name loads; drop a user copy",
        description="List the models (the user's copy wins over the shipped one of its name), "
        "or drop a user copy with reset.")
    # plain parsers below: what they do not know goes up to `models`' strict parser, which
    # names it with its usage (as for every subcommand)
    sub = p.add_subparsers(dest="action", required=True, metavar="ACTION",
                           parser_class=argparse.ArgumentParser)
    ls = sub.add_parser("list", allow_abbrev=False,
                        help="each model, its source (shipped | user) and folder")
    ls.add_argument("--json", action="store_true", help="print the list as JSON")
    reset = sub.add_parser(
        "reset", allow_abbrev=False,
        help="remove the user copy of NAME: the shipped model is used again")
    reset.add_argument("name", metavar="NAME", help="model name")
    reset.add_argument("--only-copy", action="store_true",
                       help="also when NAME has no shipped model (the model is then deleted)")
    for q in (ls, reset):
        q.add_argument("--models", metavar="DIR",
                       help="the user's models folder (default: $SHAPESPACE_MODELS or the "
                       "platform's user data folder)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from shapespace.app.service.user_data import drop_user_copy, model_copies, user_models_dir

    root = Path(args.models) if args.models else user_models_dir()
    if args.action == "reset":
        removed = drop_user_copy(args.name, root, only_copy=args.only_copy)
        left = {r["name"]: r for r in model_copies(root)}.get(args.name)
        print(f"removed the user copy {removed}")
        if left is not None:
            print(f"{args.name} now loads the {left['source']} copy: {left['folder']}")
        return 0
    rows = model_copies(root)
    if args.json:
        print(json.dumps({"user_folder": str(root), "models": rows}, indent=2))
        return 0
    print(f"user models folder: {root}")
    for r in rows:
        extra = "  (hides the shipped one: shapespace models reset " + r["name"] + ")" \
            if r["shadows"] else ""
        print(f"{r['name']:<16} {r['source']:<8} {r['folder']}{extra}")
    return 0

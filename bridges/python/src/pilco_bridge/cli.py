"""The command line of a plant program, as ``lab`` calls it
(docs/protocol.md §7):

* ``<program> resolve --experiment FILE``: check the experiment, print the
  resolved settings as TOML (``plots = false`` and ``[settings]``), or exit
  1 with the field to fix on stderr;
* ``<program> --config plant.toml --run RUN --mode client --connect EP
  --node NAME [--realtime]``: serve the plant until SIGTERM or SIGINT.

:func:`main` does both for a plant given as two functions: ``resolve(view)``
returning the settings (a dict) and ``build(settings)`` returning
``(plant, cost)``.
"""

from __future__ import annotations

import argparse
import logging
import math
import os
import signal
import sys
import tomllib
from pathlib import Path
from typing import Callable, Optional, Sequence

import zenoh

from .experiment import FieldError, PlantView, load_view
from .auth import Auth, parse_secret, secret_from_env
from .plant import Plant, PlantNode, Timing, client_config
from .supervision import parent_gone
from .wire import WireError

Resolve = Callable[[PlantView], dict]
Build = Callable[[dict], tuple]


def _toml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if not math.isfinite(v):
            raise ValueError(f"{v} cannot be written in TOML settings")
        return repr(v)
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"').replace("\n", "\\n") + '"'
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{_key(k)} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise ValueError(f"{v!r} cannot be written in TOML settings")


def _key(k: str) -> str:
    return k if k.replace("_", "").replace("-", "").isalnum() else _toml_value(k)


def to_toml(table: dict, prefix: str = "") -> str:
    """``table`` as TOML text: scalars and arrays first, then sub-tables."""
    lines, subs = [], []
    for k, v in table.items():
        if isinstance(v, dict):
            subs.append((k, v))
        else:
            lines.append(f"{_key(k)} = {_toml_value(v)}")
    out = "\n".join(lines) + ("\n" if lines else "")
    for k, v in subs:
        name = f"{prefix}.{_key(k)}" if prefix else _key(k)
        out += f"\n[{name}]\n" + to_toml(v, name)
    return out


def resolve_output(settings: dict, plots: bool = False) -> str:
    """What ``resolve`` prints."""
    return f"plots = {'true' if plots else 'false'}\n" + to_toml({"settings": settings})


def serve_parser(prog: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description="Serve the plant on the PILCO Lab bus.")
    p.add_argument("--config", type=Path, help="the resolved settings (plant.toml)")
    p.add_argument("--run", default="default", help="run namespace: keys live under pilco/<run>/")
    p.add_argument("--mode", choices=("client", "peer", "router"), default="client")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT")
    p.add_argument("--node", default=prog, help="node name (liveliness key alive/<node>)")
    p.add_argument("--realtime", action="store_true",
                   help="step on the wall clock every dt; late actions get the fallback")
    p.add_argument("--fallback", choices=("hold-last", "zero"), default="hold-last")
    p.add_argument("--action-deadline-ms", type=float, default=None, metavar="MS")
    p.add_argument("--format", choices=("json",), default="json",
                   help="wire format of what the plant publishes: JSON only (lab passes "
                        "--format json for `lab run --format json`)")
    p.add_argument("--run-secret-file", type=Path, default=None, metavar="FILE",
                   help="the run secret (64 hex digits; lab writes <run dir>/run-secret); "
                        "default: $PILCO_RUN_SECRET; with neither, sender checks are off")
    p.add_argument("--learner-node", default="learner",
                   help="the only sender accepted on `episode` (with a run secret)")
    p.add_argument("--runner-node", default="policy-runner",
                   help="the only sender accepted on `action` (with a run secret)")
    return p


def auth_of(args: argparse.Namespace) -> Auth:
    """The node's sender checks: the secret of --run-secret-file, else
    $PILCO_RUN_SECRET, else none (off)."""
    if args.run_secret_file is not None:
        secret = parse_secret(args.run_secret_file.read_text(), str(args.run_secret_file))
    else:
        secret = secret_from_env()
    return Auth(secret, args.node, learner=args.learner_node, runner=args.runner_node)


def init_logging() -> None:
    level = os.environ.get("PILCO_LOG", "INFO").upper()
    logging.basicConfig(level=getattr(logging, level, logging.INFO), stream=sys.stderr,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def read_settings(path: Optional[Path]) -> dict:
    if path is None:
        raise SystemExit("--config <plant.toml> is required (what `resolve` printed under [settings])")
    with open(path, "rb") as f:
        return tomllib.load(f)


def serve(plant: Plant, cost, args: argparse.Namespace) -> int:
    """Opens the session, serves until SIGTERM/SIGINT, closes everything."""
    timing = Timing(args.realtime, args.fallback,
                    None if args.action_deadline_ms is None else args.action_deadline_ms / 1000)
    try:
        auth = auth_of(args)
    except (OSError, ValueError) as e:
        raise SystemExit(f"error: {e}") from None
    session = zenoh.open(client_config(args.connect, args.listen, args.mode))
    node = PlantNode(plant, cost, session, args.run, args.node, timing, auth=auth)
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: node.stop())
    try:
        # Started by lab: stop (as on SIGTERM) when lab dies, whatever kills it.
        try:
            gone = parent_gone()
        except (OSError, ValueError) as e:
            raise SystemExit(f"error: {e}") from None
        if gone:
            logging.getLogger(__name__).info("the supervising parent is gone, shutting down")
            return 0
        node.start()
        node.serve()
    finally:
        node.close()
        plant.close()
        session.close()
    return 0


def main(prog: str, resolve: Resolve, build: Build,
         argv: Optional[Sequence[str]] = None) -> int:
    """The plant program: ``resolve --experiment FILE``, or serve."""
    argv = list(sys.argv[1:] if argv is None else argv)
    init_logging()
    if argv[:1] == ["resolve"]:
        p = argparse.ArgumentParser(prog=f"{prog} resolve",
                                    description="Check an experiment, print the resolved settings.")
        p.add_argument("--experiment", type=Path, required=True)
        a = p.parse_args(argv[1:])
        try:
            settings = resolve(load_view(a.experiment))
            # Resolving the result again must give the same (lab's contract).
            sys.stdout.write(resolve_output(settings))
        except (FieldError, ValueError) as e:
            print(f"{prog}: error: {e}", file=sys.stderr)
            return 1
        return 0
    args = serve_parser(prog).parse_args(argv)
    try:
        plant, cost = build(read_settings(args.config))
    except (FieldError, WireError, ValueError, OSError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 1
    return serve(plant, cost, args)

"""``comtraq`` console command: train / evaluate / plot / bench."""

from __future__ import annotations

import argparse
import sys
from dataclasses import fields

from sb3_comtraq.train import TrainArgs


def _add_train_parser(sub) -> None:
    p = sub.add_parser("train", help="meta-train the DQN scheduler (or the vanilla DQN baseline)")
    defaults = TrainArgs()
    for f in fields(TrainArgs):
        if f.name in ("env_kwargs", "hyperparams"):
            continue
        flag = "--" + f.name.replace("_", "-")
        default = getattr(defaults, f.name)
        doc = f.metadata.get("help", "")
        if isinstance(default, bool):
            p.add_argument(flag, action=argparse.BooleanOptionalAction, default=default, help=doc)
        else:
            p.add_argument(flag, type=type(default), default=default, help=f"{doc} (default: {default})")
    p.add_argument("--env-kwargs", nargs="*", default=[], metavar="KEY=VALUE", help="environment options, e.g. noise=paper n_particles=500 (values parsed as YAML)")
    p.add_argument("--hyperparams", nargs="*", default=[], metavar="KEY=VALUE", help="DQN hyperparameters overriding the YAML, e.g. gamma=0.99 learning_rate=1e-4")
    p.set_defaults(func=_run_train)


def _parse_kwargs(items: list[str]) -> dict:
    import yaml

    out = {}
    for item in items:
        if "=" not in item:
            raise SystemExit(f"expected KEY=VALUE, got {item!r}")
        key, value = item.split("=", 1)
        parsed = yaml.safe_load(value)
        if isinstance(parsed, str):  # YAML 1.1 reads "1e-4" as text
            try:
                parsed = float(parsed)
            except ValueError:
                pass
        out[key] = parsed
    return out


def _run_train(args: argparse.Namespace) -> None:
    from sb3_comtraq.train import train

    kwargs = {f.name: getattr(args, f.name) for f in fields(TrainArgs) if f.name not in ("env_kwargs", "hyperparams")}
    train(TrainArgs(**kwargs, env_kwargs=_parse_kwargs(args.env_kwargs), hyperparams=_parse_kwargs(args.hyperparams)))


def _add_bench_parser(sub) -> None:
    p = sub.add_parser("bench", help="MPC latency, env and DQN steps per second, memory (one table)")
    p.add_argument("--quick", action="store_true", help="fewer repetitions (smoke run)")
    p.add_argument("--out", default="", help="also write the table as Markdown to this file")
    p.set_defaults(func=lambda a: __import__("sb3_comtraq.bench", fromlist=["main"]).main(quick=a.quick, out=a.out))


def build_parser() -> argparse.ArgumentParser:
    from sb3_comtraq.cli_eval import add_evaluate_parser, add_plot_parser

    parser = argparse.ArgumentParser(prog="comtraq", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    _add_train_parser(sub)
    add_evaluate_parser(sub)
    add_plot_parser(sub)
    _add_bench_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> None:
    args = build_parser().parse_args(argv)
    try:
        args.func(args)
    except (ValueError, KeyError, FileNotFoundError) as exc:
        sys.exit(f"comtraq {args.command}: error: {exc}")


if __name__ == "__main__":
    main()

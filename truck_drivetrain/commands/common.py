"""Options shared by several subcommands: the truck, the model variant."""
from __future__ import annotations

import argparse

from ..model import VARIANTS, ModelError, get_variant
from ..params import Params, load_params


def _variant(text: str) -> str:
    # a built-in name, a registered one, or a user's variant by import path
    try:
        get_variant(text)
    except ModelError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return text


def add_model_options(p, *, default_config=None):
    p.add_argument('--config', metavar='YAML', default=default_config,
                   help='truck parameters, ROS 2 params format (default: the built-in Table 1 values, '
                        'the same as config/truck.yaml)')
    p.add_argument('--model', type=_variant, default='paper', metavar='|'.join(VARIANTS),
                   help="model variant: 'paper' (as the paper, tied to ground) or 'series' "
                        "(a driveline that rolls), or a variant of your own as 'package.module:NAME'; "
                        'default paper')


def params_from_args(args) -> Params:
    return load_params(args.config) if args.config else Params()

"""`xstreamvggt eval depth|pose|recon|efficiency`: the paper's benchmarks for any cache setting."""

from __future__ import annotations

import argparse
import sys

from ..images import PATCH_SIZE, model_input_size
from . import CLIError
from .options import (
    HelpFormatter,
    add_cache_options,
    add_model_options,
    add_resize_options,
    add_size_option,
    cache_config_from_args,
    cache_defaults,
    load_model_from_args,
    model_source_from_args,
    size_from_args,
)

DEFAULT_LENGTHS = "50,100,200,300,400,500,600,700,800,900,1000"


# The paper's XStreamVGGT setting (kv_bits: 4, or 16 with --cache full).
CACHE_DEFAULTS = cache_defaults(policy="xstream", max_tokens=2048)


class _TaskParser(argparse.ArgumentParser):
    """A task's parser reports arguments it does not know itself, so the message names the task
    (`xstreamvggt eval pose: error: ...`), not the top-level program."""

    def parse_known_args(self, args=None, namespace=None):
        parsed, extras = super().parse_known_args(args, namespace)
        if extras:
            hint = ""
            if self.prog.endswith(" pose") and any(a.split("=")[0] == "--align" for a in extras):
                hint = " (pose trajectories are always Sim(3)-aligned: there is no --align for pose)"
            self.error(f"unrecognized arguments: {' '.join(extras)}{hint}")
        return parsed, extras


def register(subparsers) -> None:
    from ..eval.datasets import datasets_for

    top = subparsers.add_parser("eval", help="reproduce the paper's tables and efficiency curves",
                                description=__doc__)
    sub = top.add_subparsers(dest="eval_command", metavar="TASK", parser_class=_TaskParser)
    top.set_defaults(func=lambda args: (top.print_help(), 2)[1])

    helps = {"depth": "video depth (Abs Rel, delta<1.25) on sintel, bonn, kitti",
             "pose": "camera pose (ATE, RPE trans, RPE rot) on tum, scannet",
             "recon": "3D reconstruction (Acc, Comp, NC) on 7scenes, nrgbd"}
    for task, text in helps.items():
        p = sub.add_parser(task, help=text, description=text + ". See docs/eval.md.", formatter_class=HelpFormatter)
        p.add_argument("--dataset", required=True, choices=datasets_for(task))
        p.add_argument("--root", required=True, help="folder holding the preprocessed data set (layout: docs/eval.md)")
        p.add_argument("--out", required=True, help="results folder (resumable: finished sequences are kept)")
        p.add_argument("--sequences", help="comma-separated sequence names (default: the protocol's list / all found)")
        add_resize_options(p)
        p.add_argument("--max-frames", type=int, default=None,
                       help="truncate sequences (default: the protocol's; the paper's Bonn/KITTI rows use 30)")
        p.add_argument("--stride", type=int, default=None, help="keep every N-th frame (default: the protocol's)")
        p.add_argument("--label", default=None, help="name of this run's row in the table")
        p.add_argument("--no-progress", action="store_true", help="no progress bars")
        if task == "depth":
            p.add_argument("--align", default="scale", choices=["scale", "median", "scale&shift", "lstsq", "metric"],
                           help="per-sequence depth alignment (default: scale, as StreamVGGT)")
            p.add_argument("--max-depth", type=float, default=None,
                           help="GT depth cap in metres (default: sintel/bonn 70, kitti none); <= 0 for none")
        if task == "recon":
            p.add_argument("--align", default="median", choices=["median", "umeyama", "none"],
                           help="prediction-to-GT alignment before ICP (default: median, as StreamVGGT)")
            p.add_argument("--icp-threshold", type=float, default=0.1,
                           help="ICP correspondence distance in metres; <= 0 disables ICP")
            p.add_argument("--crop", type=int, default=224,
                           help="centre crop (pixels, model grid) of each view's points; <= 0 for the whole view")
        add_model_options(p.add_argument_group("model"))
        add_cache_options(p.add_argument_group("cache (defaults: the paper's XStreamVGGT setting)"), CACHE_DEFAULTS)
        p.set_defaults(func=run_task, task=task)

    e = sub.add_parser("efficiency", help="memory and FPS vs sequence length for cache configurations (PNG + table)",
                       description="Stream synthetic frames through one session per cache configuration and record "
                                   "FPS, cache bytes and peak memory at each length. See docs/eval.md.",
                       formatter_class=HelpFormatter)
    e.add_argument("--configs", default="full,xstream:2048:4",
                   help="comma-separated POLICY[:TOKENS[:BITS]] entries, e.g. full,xstream:2048:16,xstream:2048:4")
    e.add_argument("--lengths", default=DEFAULT_LENGTHS, help="sequence lengths to report (frames)")
    add_size_option(e, help=f"frame width, pixels (a multiple of {PATCH_SIZE}); the height is 3/4 of it unless "
                            "--height")
    e.add_argument("--height", type=int, default=None,
                   help=f"frame height (default: 3/4 of --size, rounded to a multiple of {PATCH_SIZE})")
    e.add_argument("--memory-limit-gb", type=float, default=None,
                   help="mark OOM once peak memory (CUDA: allocated; CPU: process RSS) exceeds this; "
                        "emulates a smaller device")
    e.add_argument("--out", required=True, help="folder for NAME.json, NAME.md and NAME.png")
    e.add_argument("--name", default="efficiency", help="file name stem of the outputs (default: efficiency)")
    e.add_argument("--title", default=None, help="plot title (default names model and device)")
    e.add_argument("--no-progress", action="store_true")
    m = e.add_argument_group("model (--model-config without --weights: random weights of that config; timing does "
                             "not depend on the weights)")
    add_model_options(m)
    m.add_argument("--random-weights", action="store_true",
                   help="with no model flag: time a randomly initialised streamvggt-1b (1.26B parameters, 5 GB; "
                        "minutes per length on a CPU)")
    e.set_defaults(func=run_efficiency)


# ------------------------------------------------------------------------------------------------


def _announced_model(args, what: str):
    """load_model_from_args, saying on stderr what is built before (it can take minutes) and its size after."""
    import time

    from ..weights import KNOWN_HUB_FILES

    source = model_source_from_args(args)
    label = source.name  # a random model's name says "random weights"; a file's says nothing it cannot know
    if source.checkpoint and source.checkpoint.partition(":")[0] in KNOWN_HUB_FILES:
        label += " (trained weights)"  # the published checkpoints
    print(f"{what}: building {label} on {args.device}...", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    model = load_model_from_args(args)
    params = sum(p.numel() for p in model.parameters())
    print(f"{what}: built {params / 1e6:.1f} M parameters on {model.device} in {time.monotonic() - t0:.1f} s",
          file=sys.stderr, flush=True)
    return model


def _cache_label(cc) -> str:
    if cc.policy == "full":
        return "full cache" + ("" if cc.kv_bits == 16 else f", {cc.kv_bits}-bit")
    bits = "fp" if cc.kv_bits == 16 else f"int{cc.kv_bits}"
    return f"{cc.policy} {cc.max_tokens} tok, {bits}"


def _require_positive(args, *names: str) -> None:
    """Options that default to None (the protocol's / derived value) must be > 0 when given: a
    0 would silently mean the default and a negative count would cut frames off the end."""
    for name in names:
        value = getattr(args, name)
        if value is not None and not value > 0:
            raise CLIError(f"--{name.replace('_', '-')} must be positive, got {value}")


def run_task(args) -> int:
    from dataclasses import asdict

    from ..eval.datasets import LayoutError, get_dataset
    from ..eval.runner import (
        EvalSettings,
        SequenceError,
        SettingsMismatch,
        check_run_settings,
        check_sequences,
        run_evaluation,
    )
    from ..session import StreamingSession

    _require_positive(args, "max_frames", "stride")
    size = size_from_args(args)
    source = model_source_from_args(args)
    dataset = get_dataset(args.dataset, args.task)
    spec = dataset.spec
    cache_cfg = cache_config_from_args(args, CACHE_DEFAULTS)
    max_depth = getattr(args, "max_depth", None)
    if args.task == "depth":
        max_depth = spec.max_depth if max_depth is None else (max_depth if max_depth > 0 else None)
    settings = EvalSettings(
        task=args.task, dataset=spec.name,
        model=args.checkpoint or (source.name if source.untrained else f"{args.model_config} + {args.weights}"),
        cache=asdict(cache_cfg), align=args.align if hasattr(args, "align") else "sim3",
        image_size=size, preprocess=args.resize,
        max_depth=max_depth if args.task == "depth" else None,
        post_clip_max=spec.post_clip_max if args.task == "depth" else None,
        stride=args.stride or spec.stride, max_frames=args.max_frames or spec.max_frames,
        crop=(args.crop if args.crop > 0 else None) if args.task == "recon" else None,
        icp_threshold=(args.icp_threshold if args.icp_threshold > 0 else None) if args.task == "recon" else None,
        dtype=args.dtype,
        sequences=[s for s in args.sequences.split(",") if s] if args.sequences else None,
    )
    # Check the data (the ground truth each pending sequence needs too) and the output folder before
    # loading a large model.
    try:
        check_run_settings(args.out, settings)
        check_sequences(dataset, args.root, settings, args.out)
    except (LayoutError, SettingsMismatch, SequenceError) as e:
        raise CLIError(str(e)) from None
    model = _announced_model(args, f"eval {args.task}: evaluating {settings.model}")
    device = model.device

    def session_factory():
        try:
            return StreamingSession(model, cache_cfg, device=device, dtype=args.dtype)
        except (ValueError, NotImplementedError) as e:
            raise CLIError(f"cannot open a session with cache {_cache_label(cache_cfg)}: {e}") from None

    session_factory().close()  # fail fast on an unsupported cache / dtype
    label = args.label or _cache_label(cache_cfg)
    try:
        results = run_evaluation(dataset, args.root, settings, session_factory, args.out, label=label,
                                 progress=not args.no_progress, log=lambda s: print(s, file=sys.stderr))
    except (LayoutError, SettingsMismatch, SequenceError) as e:
        raise CLIError(str(e)) from None
    from pathlib import Path

    print((Path(args.out) / "results.md").read_text().split("## Per sequence")[0].rstrip())
    print(f"\nresults: {Path(args.out) / 'results.json'}")
    return 0 if results["sequences"] else 1


def _parse_lengths(text: str) -> list[int]:
    """`--lengths` '50,100,200' -> sorted distinct frame counts (CLIError naming the flag)."""
    lengths = set()
    for item in (x.strip() for x in text.split(",")):
        if not item:
            continue
        try:
            n = int(item)
        except ValueError:
            n = 0
        if n < 1:
            raise CLIError(f"--lengths must be comma-separated positive frame counts (e.g. 50,100,200), "
                           f"got {item!r}")
        lengths.add(n)
    if not lengths:
        raise CLIError("--lengths must be comma-separated positive frame counts (e.g. 50,100,200), got none")
    return sorted(lengths)


def run_efficiency(args) -> int:
    from pathlib import Path

    from ..eval.efficiency import parse_configs, run_efficiency as measure, write_outputs

    try:
        configs = parse_configs(args.configs)
    except ValueError as e:
        raise CLIError(f"--configs: {e}") from None
    lengths = _parse_lengths(args.lengths)
    _require_positive(args, "height", "memory_limit_gb")
    width = size_from_args(args)
    height = args.height or model_input_size(3, 4, "crop", width)[0]  # a 4:3 camera in crop mode
    if height % PATCH_SIZE:
        raise CLIError(f"--height must be a multiple of {PATCH_SIZE}, got {height}")
    no_model = not (args.checkpoint or args.model_config or args.random_model)
    if no_model and not args.random_weights:
        raise CLIError("no model: pass --checkpoint, --model-config (+ --weights), --random-model PRESET, or "
                       "--random-weights to time a randomly initialised streamvggt-1b (1.26B parameters)")
    if args.random_weights and not no_model:
        raise CLIError("--random-weights is for runs without a model flag; drop it or the model flags")
    model_name = args.checkpoint or args.model_config or args.random_model or "streamvggt-1b"
    if not (args.checkpoint or args.weights or args.random_model):  # timing only: random weights will do
        args.random_model, args.model_config = args.model_config or "streamvggt-1b", None
    model = _announced_model(args, f"eval efficiency: timing {model_name}")
    device = model.device
    report = measure(model, configs, lengths, (height, width), device=device, dtype=args.dtype,
                     memory_limit_bytes=None if args.memory_limit_gb is None else int(args.memory_limit_gb * 2**30),
                     progress=not args.no_progress, model_name=str(model_name),
                     command="xstreamvggt " + " ".join(sys.argv[1:]))
    paths = write_outputs(report, Path(args.out), title=args.title, stem=args.name)
    print(Path(paths["md"]).read_text())
    print(f"plot: {paths['png']}")
    return 0

"""``foam imagine``: train, generate and evaluate goal imagination (parsing only; the work is
in ``foam.goal.imagine``)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def cmd_imagine_train(args: argparse.Namespace) -> None:
    from foam.goal.imagine.config import ImagineConfig
    from foam.goal.imagine.training import train_imagination

    settings = {"kind": args.kind, "space": args.space, "batch_size": args.batch_size, "lr": args.lr,
                "vae_steps": args.vae_steps, "seed": args.seed, "pretrained": args.from_pretrained,
                "mixed_precision": args.mixed_precision}
    if args.vae_channels is not None:
        settings["vae_channels"] = tuple(int(c) for c in args.vae_channels.split(","))
    if args.size is not None:
        settings["image_size"] = args.size
    if args.channels is not None:
        settings["channels"] = tuple(int(c) for c in args.channels.split(","))
    config = None if args.resume else ImagineConfig(**settings)
    result = train_imagination(args.data, args.out, args.steps, config, resume=args.resume,
                               save_every=args.save_every, log_every=args.log_every)
    print(json.dumps(result.to_dict()) if args.json else
          f"imagination model: {result.step} steps in {result.seconds:.0f} s "
          f"(VAE {result.vae_seconds:.0f} s), {result.train_pairs} training pairs, "
          f"{result.held_out_pairs} held out; checkpoint {result.checkpoint}")


def cmd_imagine_generate(args: argparse.Namespace) -> None:
    from foam.cli import _atomic_png
    from foam.data.dataset import resize_frames
    from foam.goal.imagine.model import load_imaginer
    from foam.goal.imagine.pairs import read_image

    model = load_imaginer(args.checkpoint)
    image = read_image(args.image)
    goal = model.generate(image[None], [args.instruction], [args.seed], args.steps,
                          args.image_guidance, args.text_guidance)[0]
    # The interface promises the input's size; the model imagines at its own.
    goal = resize_frames(goal[None], image.shape[:2])[0]
    _atomic_png(Path(args.out), goal)
    print(f"wrote {args.out} ({goal.shape[0]}x{goal.shape[1]})")


def cmd_imagine_batch(args: argparse.Namespace) -> None:
    from foam.goal.imagine.provider import ImaginedGoals

    from foam.data.episode import episode_files

    goals = ImaginedGoals(args.checkpoint, args.steps)
    files = episode_files(args.data)
    goals.prepare(files)
    print(f"{len(files)} imagined goals in {goals.folder(Path(args.data))}")


def cmd_imagine_eval(args: argparse.Namespace) -> None:
    from foam.goal.imagine.metrics import evaluate_imagination

    report = evaluate_imagination(args.checkpoint, args.data, steps=args.steps, grid=args.grid,
                                  image_guidance=args.image_guidance, text_guidance=args.text_guidance,
                                  grid_rows=args.grid_rows)
    if args.json:
        print(json.dumps(report))
        return
    print(f"{report['held_out']} held-out episodes at {report['image_size'][0]}x{report['image_size'][1]}, "
          f"{report['sample_steps']} sampling steps; sibling features: {report['feature_space']}")
    print(f"{'goal':<12} {'PSNR dB':>8} {'SSIM':>6} {'sibling acc':>12}")
    for name, score in report["methods"].items():
        accuracy = "–" if score["sibling_accuracy"] is None else \
            f"{score['sibling_accuracy']:.1%} of {score['sibling_trials']}"
        print(f"{name:<12} {score['psnr']:>8.2f} {score['ssim']:>6.3f} {accuracy:>12}")


def add_imagine_parser(sub, parse_size) -> None:
    imagine = sub.add_parser("imagine", help="goal imagination: train, generate, evaluate "
                                             "(InstructPix2Pix-style, for VLM-FoAM)").add_subparsers(
        dest="imagine_command", required=True)
    p = imagine.add_parser("train", help="train the imagination model on episodes / JSONL triplets")
    p.add_argument("--data", nargs="+", required=True,
                   help="episode folders and/or JSONL files of {input, edited, instruction}")
    p.add_argument("--out", required=True)
    p.add_argument("--steps", type=int, default=2000, help="total denoiser steps, counting before a resume")
    p.add_argument("--from-pretrained", default=None, metavar="ID_OR_DIR",
                   help="fine-tune a full InstructPix2Pix checkpoint (e.g. timbrooks/instruct-pix2pix)")
    p.add_argument("--kind", default="diffusion", choices=["diffusion", "regression"])
    p.add_argument("--space", default="latent", choices=["latent", "pixel"])
    p.add_argument("--size", type=parse_size, default=None, help="HxW of the model (default 96x128)")
    p.add_argument("--channels", default=None, help="UNet widths, e.g. 64,128,128")
    p.add_argument("--vae-steps", type=int, default=400)
    p.add_argument("--vae-channels", default=None, help="VAE widths, e.g. 16,32,64 (two halvings: 4x smaller latents)")
    p.add_argument("--mixed-precision", default="no", choices=["no", "bf16"],
                   help="bf16 autocast for training (about 2x faster on AMX CPUs)")
    p.add_argument("--batch-size", type=int, default=16)
    p.add_argument("--lr", type=float, default=3e-4)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save-every", type=int, default=500)
    p.add_argument("--log-every", type=int, default=10)
    p.add_argument("--resume", action="store_true", help="continue OUT from checkpoints/last, exactly")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_imagine_train)

    p = imagine.add_parser("generate", help="imagine one goal image (written at the input's size)")
    p.add_argument("checkpoint")
    p.add_argument("--image", required=True, help="the first frame (PNG/JPEG)")
    p.add_argument("--instruction", required=True)
    p.add_argument("--out", required=True, help="PNG to write")
    p.add_argument("--steps", type=int, default=None, help="sampling steps (default: the model's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--image-guidance", type=float, default=None, help="override the model's image guidance")
    p.add_argument("--text-guidance", type=float, default=None, help="override the model's text guidance")
    p.set_defaults(func=cmd_imagine_generate)

    p = imagine.add_parser("batch", help="imagine the goal of every episode of a folder (cached "
                                         "where `foam train --goal-source generated:CKPT` reads it)")
    p.add_argument("checkpoint")
    p.add_argument("--data", required=True)
    p.add_argument("--steps", type=int, default=None)
    p.set_defaults(func=cmd_imagine_batch)

    p = imagine.add_parser("eval", help="PSNR, SSIM and sibling accuracy on held-out episodes")
    p.add_argument("checkpoint")
    p.add_argument("--data", nargs="+", required=True)
    p.add_argument("--steps", type=int, default=None, help="sampling steps (default: the model's)")
    p.add_argument("--grid", default=None, help="also write a (first, imagined, true) PNG grid here")
    p.add_argument("--grid-rows", type=int, default=6)
    p.add_argument("--image-guidance", type=float, default=None, help="override the model's image guidance")
    p.add_argument("--text-guidance", type=float, default=None, help="override the model's text guidance")
    p.add_argument("--json", action="store_true")
    p.set_defaults(func=cmd_imagine_eval)

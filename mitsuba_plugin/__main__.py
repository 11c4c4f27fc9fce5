"""Command line: ``python -m mitsuba_plugin <command>``.

``demo``    the main job: plot a generated map, its SH reconstruction and warp samples, then render
            scenes/main.xml with envmap and with sh_envmap at equal samples and compare the two.
``render``  render a Mitsuba scene with the plugins registered: EXR and tone-mapped PNG.
``maps``    write the generated environment maps (scenes/maps/blocky.exr, sunsky.exr).
``report``  error against run time of every sampling method on the shipped scenes (CSV, plots, table).
"""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m mitsuba_plugin", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)

    demo = sub.add_parser("demo", help="warp plot of a generated map, then envmap vs sh_envmap renders")
    demo.add_argument("--out", default="out", help="output folder (default: out)")
    demo.add_argument("--map", default="blocky", choices=["blocky", "sunsky", "studio"], help="generated map (default: blocky)")
    demo.add_argument("--order", type=int, default=6, help="SH order (default: 6)")
    demo.add_argument("--depth", type=int, default=8, help="warp depth (default: 8)")
    demo.add_argument("--epsilon", type=float, default=0.1, help="robust clamping bound (default: 0.1)")
    demo.add_argument("--samples", type=int, default=4000, help="samples to draw (default: 4000)")
    demo.add_argument("--scene", default=None, help="scene to compare the emitters on, with the emitter, spp "
                      "and res parameters of scenes/*.xml (default: scenes/main.xml of this checkout)")
    demo.add_argument("--spp", type=int, default=64, help="samples per pixel of each render (default: 64)")
    demo.add_argument("--res", type=int, default=256, help="image width = height (default: 256)")
    demo.add_argument("--variant", default=None, help="Mitsuba variant (default: llvm_ad_rgb, else scalar_rgb)")
    demo.add_argument("--no-render", action="store_true", help="only the warp plot")

    render = sub.add_parser("render", help="render a scene with the plugins registered")
    render.add_argument("scene", help="Mitsuba XML scene")
    render.add_argument("-o", "--output", default=None, help="output EXR (default: out/<scene name>.exr); "
                        "the tone-mapped PNG goes beside it")
    render.add_argument("--variant", default=None, help="Mitsuba variant (default: llvm_ad_rgb, or scalar_rgb "
                        "where Dr.Jit has no usable libLLVM)")
    render.add_argument("--spp", type=int, default=None, help="samples per pixel (default: the scene's)")
    render.add_argument("-D", dest="defines", action="append", metavar="KEY=VALUE",
                        help="scene parameter, e.g. -D res=128 -D emitter=envmap (repeatable)")
    render.add_argument("-q", "--quiet", action="store_true", help="no progress bar")

    report = sub.add_parser("report", help="error against run time for every method on every scene")
    report.add_argument("--scenes", nargs="+", default=None, metavar="S.xml",
                        help="scenes (default: scenes/main.xml, blocky.xml, sunsky.xml, glossy.xml); a scene "
                        "with parameters is one quoted argument, e.g. \"scenes/main.xml envmap=museum.exr\"; "
                        "any Mitsuba scene with one envmap emitter in its file works (its emitter is swapped per "
                        "method, its film scaled to --res)")
    report.add_argument("--methods", nargs="+", default=None, metavar="M",
                        help="methods (default: all: envmap envmap-mis robust-0.001 robust-0.01 robust-0.1 "
                        "robust-0.5 offset clamp uniform bsdf auto default product sh_bsdf sh_path; also robust-<eps> for "
                        "another epsilon and sh_path-<n> for sh_path with n emitter samples at a path's first vertex)")
    report.add_argument("--seconds", type=float, default=240.0,
                        help="time budget that scales the whole run (default: 240, about 5 minutes in all on 2 cores)")
    report.add_argument("--repeats", type=int, default=3,
                        help="independent renders per rung (default: 3; more tighten the ratios)")
    report.add_argument("--estimators", nargs="+", default=["nee", "mis"], choices=["nee", "mis"],
                        help="nee (light sampling alone) and/or mis (the path tracer) (default: both)")
    report.add_argument("--out", default="out/report", help="output folder (default: out/report)")
    report.add_argument("--res", type=int, default=128,
                        help="image width = height; for a scene of one's own, its longer side (default: 128)")
    report.add_argument("--variant", default="llvm_ad_rgb", help="Mitsuba variant (default: llvm_ad_rgb)")
    report.add_argument("--max-depth", type=int, default=None,
                        help="the path tracers' max_depth, -1 for no limit (default: 4 for the shipped scenes; "
                        "for a scene of one's own, its integrator's, or -1 where it names none)")
    report.add_argument("-q", "--quiet", action="store_true", help="no progress bar")

    maps = sub.add_parser("maps", help="write the generated environment maps as EXR files")
    maps.add_argument("--out", default="scenes/maps", help="output folder (default: scenes/maps)")

    args = parser.parse_args(argv)
    if args.command == "demo":
        from .tools.demo import compare, run
        from .tools.render import RenderError

        try:
            run(args.out, args.map, args.order, args.depth, args.epsilon, args.samples)
            if not args.no_render:
                compare(args.out, args.scene, args.spp, args.res, args.variant)
        except (ValueError, RenderError) as e:
            parser.exit(2, f"{parser.prog} demo: error: {e}\n")
    elif args.command == "render":
        from .tools.render import RenderError, run

        try:
            run(args.scene, args.output, args.variant, args.spp, args.defines, progress=not args.quiet)
        except RenderError as e:
            parser.exit(2, f"{parser.prog} render: error: {e}\n")
    elif args.command == "report":
        from .tools.report import run as report

        if not args.seconds > 0:
            parser.exit(2, f"{parser.prog} report: error: --seconds: {args.seconds} must be positive\n")
        if not args.res > 0:
            parser.exit(2, f"{parser.prog} report: error: --res: {args.res} must be positive\n")
        import mitsuba as mi

        if args.variant not in mi.variants():
            parser.exit(2, f"{parser.prog} report: error: --variant: {args.variant!r} is not one of {mi.variants()}\n")
        try:
            out = report(args.scenes, args.methods, args.seconds, args.out, args.res, args.variant,
                         progress=not args.quiet, repeats=args.repeats, estimators=args.estimators,
                         max_depth=args.max_depth)
        except ValueError as e:
            parser.exit(2, f"{parser.prog} report: error: {e}\n")
        print(f"wrote {out['csv']}, {out['md']} and {', '.join(out['plots'])}")
    elif args.command == "maps":
        from .tools.maps import dynamic_range, read_exr, write_maps

        for path in write_maps(args.out).values():
            image = read_exr(path)
            print(f"wrote {path}: {image.shape[1]}x{image.shape[0]}, max/min positive luminance {dynamic_range(image):.3g}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

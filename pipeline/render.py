"""Stage `render`: camera crops + lidar BEVs (+ SoPhie's scene rasters) of every prediction target of one dataset
(pvi.sensors.render); with --sheet, the contact sheet reports/figures/sensor_samples.png
(pvi.sensors.sheet) from an existing render output."""
from __future__ import annotations

import argparse
import json
import logging
import sys
from concurrent.futures.process import BrokenProcessPool
from pathlib import Path

import pandas as pd

from pvi.data.schema import atomic_output, check_output, write_error_message
from pvi.params import load_params
from pvi.sensors.render import RenderConfig, render_dataset

log = logging.getLogger("render")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--dataset", required=True)
    ap.add_argument("--windows", required=True, type=Path, help="windows folder (extract stage)")
    ap.add_argument("--interim", required=True, type=Path, help="interim tables (ingest stage)")
    ap.add_argument("--raw", required=True, type=Path, help="dataset root the sensors table's paths are relative to")
    ap.add_argument("--out", required=True, type=Path, help="features folder to write (or, with --sheet, the PNG)")
    ap.add_argument("--sheet", action="store_true", help="write the contact sheet instead")
    ap.add_argument("--features", type=Path, help="--sheet: the render output to show")
    ap.add_argument("--splits", type=Path, help="--sheet: splits parquet (split stage)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(name)s: %(message)s")
    params = load_params()
    try:
        if args.sheet:
            return _sheet(args, params)
        cfg = RenderConfig.from_params(params, args.dataset)
        check_output(args.out, "folder", "meta.json")  # before any input is read
        for path in (args.windows / "windows.parquet", args.interim / "agents.parquet", args.raw):
            if not path.exists():
                raise FileNotFoundError(f"{path}: not found (run the {'ingest' if path.parent == args.interim else 'extract'}"
                                        f" stage{'' if path != args.raw else ', or check datasets.' + args.dataset + '.raw'})")
        # the inputs are read first, then written under a temporary name: a previous render output is
        # replaced whole on success and left as it was on any error
        with atomic_output(args.out) as tmp:
            s = render_dataset(args.windows, args.interim, args.raw, tmp, cfg)
    except (FileNotFoundError, KeyError, ValueError) as e:  # (OutputError is a ValueError)
        log.error("%s", e)
        return 1
    except BrokenProcessPool as e:
        log.error("%s: a render worker process died (%s; killed for memory? lower render.workers or "
                  "render.max_task_targets); nothing was written (an earlier output, if any, is left as it was)",
                  args.out, e)
        return 1
    except MemoryError as e:
        log.error("%s: out of memory while rendering (%s); lower render.workers or render.max_task_targets",
                  args.out, e)
        return 1
    except OSError as e:
        log.error("%s", write_error_message(args.out, e))
        return 1
    log.info("%s: %d targets -> %s (crops %dx%d from %d px, BEV %d x %d cells of %.3f m, channels %s); "
             "camera %d (in view %d), lidar %d; scene rasters (%s, %d x %d cells of %.3f m) %d; ground fits %s; "
             "%d quarantined sensor files (quarantine.csv)",
             args.dataset, s["n_targets"], args.out, cfg.out_px, cfg.out_px, cfg.crop_px, s["grid"], s["grid"],
             cfg.bev_res_m, s["bev_channels"], s["has_camera"], s["in_view_with_camera"], s["has_lidar"],
             cfg.scene_source, s["scene_grid"], s["scene_grid"], cfg.scene_res_m, s["has_scene"],
             s["ground_fit"], s["quarantined_files"])
    return 0


def _sheet(args: argparse.Namespace, params: dict) -> int:
    from pvi.sensors.sheet import contact_sheet

    if args.features is None or args.splits is None:
        log.error("--sheet needs --features and --splits")
        return 2
    check_output(args.out, "file")  # before any input is read
    if not args.splits.exists():
        raise FileNotFoundError(f"{args.splits}: not found (run the split stage)")
    shown = contact_sheet(args.features, args.interim, args.raw, args.windows, pd.read_parquet(args.splits),
                          params, args.dataset, args.out)
    log.info("wrote %s: %d %s targets + real keyframe panel (%s)", args.out, len(shown["targets"]),
             params["render"]["contact_sheet"]["split"], shown["real"])
    log.info("targets shown: %s", json.dumps(shown["targets"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())

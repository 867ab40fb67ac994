"""How much does taking the lens's distortion out of the frames matter to the tracker?  A TUM folder
whose images are pinhole (fr3's are) is re-imaged through a distorted lens (fr1's or fr2's, with the
coefficients TUM publishes): each pixel of the new camera shows what the old one saw along its ray
(colour bilinear, depth the nearest pixel; black and 0 where the ray leaves the old image).
``experiments/depth_calibration.py`` then tracks the copy twice, undistorted as the dataset does by
default and taken as pinhole (``dataset.distortion=[]``), beside the original folder.  Prints one JSON
object: each run's keyframes, ATE and depth error.

    python experiments/lens_distortion.py ../shared/data/tum_fr3_teddy --out /tmp/lens threads=1

The copy is named ``rgbd_dataset_freiburg1_<name>`` (or ``freiburg2``) so that the TUM reader takes
the lens's preset from its name, as it would for a real fr1 sequence.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import shutil
import sys
from pathlib import Path

import cv2
import numpy as np

import depth_calibration
from nerfslam.data.formats.tum import TUM_CAMERAS, TUM_DISTORTION, TUMConfig, tum_camera
from nerfslam.data.undistort import Distortion
from nerfslam.geometry.camera import Intrinsics

REPO = Path(__file__).resolve().parents[1]
LISTS = ("rgb.txt", "depth.txt", "groundtruth.txt", "associations.txt")


def reimage_through_lens(source: Path, target: Path, pinhole: Intrinsics, lens: Intrinsics, distortion: Distortion) -> None:
    """Write ``target``, the TUM folder ``source`` (images of the ``pinhole`` camera) as a camera
    with intrinsics ``lens`` and ``distortion`` of the same size would have seen it."""
    if distortion.model != "radtan":
        raise ValueError("reimage_through_lens: radial-tangential lenses only")
    v, u = np.mgrid[0:lens.height, 0:lens.width].astype(np.float64)
    rays = cv2.undistortPoints(np.stack([u, v], -1).reshape(-1, 1, 2), lens.K, np.asarray(distortion.coefficients))
    rays = rays.reshape(lens.height, lens.width, 2)
    map_u = (pinhole.fx * rays[..., 0] + pinhole.cx).astype(np.float32)
    map_v = (pinhole.fy * rays[..., 1] + pinhole.cy).astype(np.float32)
    target.mkdir(parents=True, exist_ok=True)
    for name in LISTS:
        if (source / name).is_file():
            shutil.copy(source / name, target / name)
    for folder, interpolation in (("rgb", cv2.INTER_LINEAR), ("depth", cv2.INTER_NEAREST)):
        (target / folder).mkdir(exist_ok=True)
        for path in sorted((source / folder).iterdir()):
            image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if image is None:
                raise ValueError(f"{path}: not an image")
            cv2.imwrite(str(target / folder / path.name),
                        cv2.remap(image, map_u, map_v, interpolation, borderMode=cv2.BORDER_CONSTANT, borderValue=0))


def calibration(config: str, overrides: list[str]) -> dict:
    """``depth_calibration``'s report of one tracking, reduced to what this comparison needs."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        code = depth_calibration.main([config, *overrides])
    if code != 0:
        raise RuntimeError(f"depth_calibration {config} {' '.join(overrides)} failed ({code})")
    report = json.loads(out.getvalue())
    return {key: report[key] for key in ("keyframes", "ate_rmse_cm", "depth_error_cm", "depth_uncertainty")}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("source", help="a TUM folder with pinhole images (e.g. an fr3 sequence)")
    parser.add_argument("--out", required=True, help="folder for the re-imaged copy")
    parser.add_argument("--lens", choices=sorted(TUM_DISTORTION), default="fr1", help="the lens to re-image through")
    parser.add_argument("--config", default=str(REPO / "conf" / "slam.yaml"))
    parser.add_argument("overrides", nargs="*", help="dotted overrides for every tracking, e.g. threads=1")
    args = parser.parse_intermixed_args(argv)  # (overrides may follow --out)
    source = Path(args.source).resolve()
    pinhole, own = tum_camera(TUMConfig(name="tum", path=str(source)), source)
    if own is not None:
        print(f"{source}: its camera is distorted already; re-image a pinhole (fr3) sequence", file=sys.stderr)
        return 2
    target = Path(args.out) / f"rgbd_dataset_freiburg{args.lens[-1]}_{source.name.removeprefix('rgbd_dataset_')}"
    lens = Intrinsics(*TUM_CAMERAS[args.lens], pinhole.width, pinhole.height)
    reimage_through_lens(source, target, pinhole, lens, Distortion("radtan", TUM_DISTORTION[args.lens]))
    tum = ["dataset=tum", *args.overrides]
    report = {"source": str(source), "lens": args.lens, "copy": str(target),
              "source_as_is": calibration(args.config, [*tum, f"dataset.path={source}"]),
              "lens_undistorted": calibration(args.config, [*tum, f"dataset.path={target}"]),
              "lens_taken_as_pinhole": calibration(args.config, [*tum, f"dataset.path={target}", "dataset.distortion=[]"])}
    print(json.dumps(report, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())

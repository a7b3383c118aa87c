#!/usr/bin/env python3
"""Resize images as the W-RIZZ reference's loader does, for checking wrizz's `resize` against it.

The authors' dataset.py reads each frame with `skimage.io.imread(path)[:, :, :3]`, resizes it
with `skimage.transform.resize(image, (H, W))` (every other argument at its default) and turns
the float result back into bytes with `skimage.img_as_ubyte`; the network sees those bytes
/ 255, normalised. This script writes, for each image given:

  OUT/<stem>.input.png   the decoded pixels (lossless), so wrizz can resize exactly these
  OUT/<stem>.float.npy   skimage.transform.resize's float64 output (values 0-1, H x W x 3)
  OUT/<stem>.ref.png     img_as_ubyte of it: the reference's network input, as bytes

Usage: resize-reference.py OUT HEIGHT WIDTH IMAGE...
Needs numpy, scipy and scikit-image (the reference's environment.yml pins 0.20.0).
Not part of wrizz's tests: its figures are recorded in docs/results.md ("Resize").
"""
import sys
from pathlib import Path

import numpy as np
import skimage
import skimage.io
import skimage.transform


def main():
    out, height, width, images = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), sys.argv[4:]
    out.mkdir(parents=True, exist_ok=True)
    for path in images:
        stem = Path(path).stem
        image = skimage.io.imread(path)[:, :, :3]
        resized = skimage.transform.resize(image, (height, width))
        skimage.io.imsave(out / f"{stem}.input.png", image, check_contrast=False)
        np.save(out / f"{stem}.float.npy", resized)
        skimage.io.imsave(out / f"{stem}.ref.png", skimage.img_as_ubyte(resized), check_contrast=False)
    print(f"{len(images)} images, skimage {skimage.__version__}, numpy {np.__version__}", file=sys.stderr)


if __name__ == "__main__":
    main()

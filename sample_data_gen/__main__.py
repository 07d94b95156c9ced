"""python -m sample_data_gen OUT [--views N] [--size WxH] [--seed S] [--path arc|random|forward]"""

import argparse
import sys
import time

from .scene import PATHS, generate, parse_size


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m sample_data_gen", description=__doc__)
    ap.add_argument("out")
    ap.add_argument("--views", type=int, default=32, help="training photos on the capture path (default 32)")
    ap.add_argument("--novel", type=int, default=8, help="novel test views off the path (default 8)")
    ap.add_argument("--size", default="480x360", help="WxH in pixels (default 480x360)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--path", choices=PATHS, default="arc", help="the training cameras: arc, random or forward (LLFF style)")
    a = ap.parse_args(argv)
    try:
        w, h = parse_size(a.size)
    except ValueError as e:
        ap.error(str(e))
    t0 = time.perf_counter()
    generate(a.out, views=a.views, novel=a.novel, width=w, height=h, seed=a.seed, path=a.path)
    print(f"wrote {a.views} views + {a.novel} novel views to {a.out} in {time.perf_counter() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())

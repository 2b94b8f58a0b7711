"""`ctvam-export --policy.path=CHECKPOINT --output=DIR`: a folder that runs the policy on an onboard computer
with OpenVINO and numpy only (docs/deploy.md, "An onboard computer without torch")."""

import argparse
from pathlib import Path

from lerobot_ctvam.export.artifact import export_policy


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ctvam-export", description=__doc__.split("\n\n")[0])
    parser.add_argument("--policy.path", dest="policy_path", required=True, help="a CT-VAM checkpoint folder")
    parser.add_argument("--output", required=True, help="the folder to write (created; files in it are replaced)")
    parser.add_argument("--weights", choices=("fp32", "int8"), default="fp32",
                        help="int8: NNCF's int8 weights, for CPUs with VNNI or AMX; needs a passing ctvam-bench int8-check")
    return parser


def main(argv=None) -> None:
    args = build_parser().parse_args(argv)
    try:
        folder = export_policy(Path(args.policy_path), Path(args.output), int8=args.weights == "int8")
    except ValueError as error:
        raise SystemExit(str(error)) from None
    from lerobot_ctvam.export.ctvam_runner import PARITY_TOLERANCE, check  # OpenVINO is there: export used it

    gaps = check(folder)
    print(f"ctvam-export: wrote {folder}: {', '.join(sorted(p.name for p in folder.iterdir()))}")
    print("largest |runner - policy| over a chunk (normalised actions): " + ", ".join(f"{k} {v:.2e}" for k, v in gaps.items()))
    if max(gaps.values()) > PARITY_TOLERANCE:
        raise SystemExit(f"ctvam-export: the runner's chunks differ from the policy's by more than {PARITY_TOLERANCE}.")


if __name__ == "__main__":
    main()

"""What a standalone agent's resident memory is made of, import by import, per runtime.

    python bench/agent_memory.py --runtime onnx
    python bench/agent_memory.py --runtime numpy
    python bench/agent_memory.py --runtime torchscript

In a fresh process: the RSS after Python itself, numpy, rclpy, the agent node's module (its
messages, the fleet and wire code, the observation layout), the runtime's library (onnxruntime
or torch; none for numpy, which runs the ONNX graph itself) and the shipped small policy opened
on that runtime (:class:`policies.runtime.PolicyRuntime`, warmed up), and which heavy packages
are loaded by then. A running agent adds its node (the DDS participant, its readers and
writers): ``bench/ros_loop.py`` reports the whole process.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import psutil

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
HEAVY = ("torch", "onnxruntime", "scipy", "pymunk", "matplotlib", "sklearn", "ray")


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runtime", choices=("onnx", "numpy", "torchscript"), default="onnx")
    args = parser.parse_args(argv)
    process = psutil.Process()
    rows = []

    def stage(name: str) -> None:
        rows.append((name, process.memory_info().rss / 2**20))

    stage("python")
    import numpy  # noqa: F401

    stage("+ numpy")
    import rclpy  # noqa: F401

    stage("+ rclpy")
    import scalecomm_ros.agent_node  # noqa: F401

    stage("+ the agent node's module")
    if args.runtime == "onnx":
        import onnxruntime  # noqa: F401

        stage("+ onnxruntime")
    elif args.runtime == "torchscript":
        import torch  # noqa: F401

        stage("+ torch")
    from policies.policy_file import read_policy_file
    from policies.runtime import PolicyRuntime

    policy = read_policy_file()
    runtime = PolicyRuntime.from_loaded(policy, policy.layout, runtime=args.runtime)
    stage(f"+ the shipped small policy on {runtime.runtime}")
    print(f"| stage ({args.runtime}) | RSS [MB] |\n|---|---:|")
    for name, rss in rows:
        print(f"| {name} | {rss:.0f} |")
    loaded = sorted({m.split(".")[0] for m in sys.modules} & set(HEAVY))
    print(f"\nheavy packages loaded: {', '.join(loaded) or 'none'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

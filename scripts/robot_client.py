#!/usr/bin/env python3
"""A minimal robot client of the NavThinker policy server, to start a robot's
own code from.

It compiles the contract (proto/navthinker/policy/v1/policy.proto) with
grpcio-tools into a temporary directory, opens a session describing the
robot's depth camera, and sends one frame and the goal per control step,
printing the action, its velocity command and the round trip. Replace
`read_depth()` and `read_goal()` with the robot's camera and odometry, and
`execute()` with its motion.

    pip install grpcio grpcio-tools
    python scripts/robot_client.py --server 127.0.0.1:50061 --steps 20 [--token-file F]

With `--json` it prints one JSON object per step (what the tests read).
"""

import argparse
import json
import math
import os
import struct
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
PROTO_ROOT = os.path.join(HERE, "..", "proto")
PROTO = "navthinker/policy/v1/policy.proto"


def load_stubs():
    """The generated messages and stub, compiled from the .proto now."""
    from grpc_tools import protoc

    out = tempfile.mkdtemp(prefix="navthinker-policy-")
    args = ["protoc", f"-I{PROTO_ROOT}", f"--python_out={out}", f"--grpc_python_out={out}", PROTO]
    if protoc.main(args) != 0:
        sys.exit(f"protoc failed on {os.path.join(PROTO_ROOT, PROTO)}")
    sys.path.insert(0, out)
    from navthinker.policy.v1 import policy_pb2, policy_pb2_grpc

    return policy_pb2, policy_pb2_grpc


def read_depth(width, height, step):
    """The robot's depth frame in metres, row-major, row 0 at the top (here: a wall 3 m ahead, coming closer)."""
    d = max(0.5, 3.0 - 0.05 * step)
    return [d] * (width * height)


def read_goal(step):
    """The goal from the robot's odometry: distance (m) and bearing (rad, counter-clockwise)."""
    return max(0.0, 4.0 - 0.2 * step), 0.3


def execute(reply):
    """Drive the robot: here, nothing."""


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--server", default="127.0.0.1:50061")
    ap.add_argument("--token-file")
    ap.add_argument("--steps", type=int, default=20)
    ap.add_argument("--width", type=int, default=0, help="frame width (default: the policy's side)")
    ap.add_argument("--height", type=int, default=0)
    ap.add_argument("--hfov", type=float, default=0.0, help="horizontal field of view, degrees (default: the policy's)")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()

    import grpc

    pb, rpc = load_stubs()
    metadata = []
    if a.token_file:
        with open(a.token_file) as f:
            metadata.append(("authorization", "Bearer " + f.read().strip()))
    channel = grpc.insecure_channel(a.server)
    stub = rpc.PolicyStub(channel)
    info = stub.Describe(pb.DescribeRequest(), metadata=metadata, timeout=10)
    w, h = a.width or info.side, a.height or info.side
    sensor = pb.Sensor(width=w, height=h, hfov_degrees=a.hfov or info.hfov_degrees, unit=pb.METRES_F32)
    opened = stub.Open(pb.OpenRequest(sensor=sensor, greedy=True, robot="robot_client.py"), metadata=metadata, timeout=10)
    sid = opened.session_id
    if not a.json:
        print(f"policy {info.method} (update {info.update}), {info.side}x{info.side} depth, {info.hfov_degrees} deg; session {sid}")
        print(f"camera rule: {opened.camera_rule}")
        for warning in opened.warnings:
            print(f"warning: {warning}")
    try:
        for step in range(a.steps):
            depth = struct.pack(f"<{w * h}f", *read_depth(w, h, step))
            rho, phi = read_goal(step)
            t = time.perf_counter()
            reply = stub.Act(pb.ActRequest(session_id=sid, depth=depth, polar=pb.PolarGoal(rho=rho, phi=phi), seq=step), metadata=metadata, timeout=10)
            rtt_ms = (time.perf_counter() - t) * 1000.0
            action = pb.Action.Name(reply.action)
            if a.json:
                print(json.dumps({"step": reply.step, "seq": reply.seq, "action": action, "probs": list(reply.probs), "v_mps": reply.command.v_mps, "omega_radps": reply.command.omega_radps, "rtt_ms": rtt_ms}))
            else:
                print(f"step {reply.step}: {action:12s} v {reply.command.v_mps:.2f} m/s, w {math.degrees(reply.command.omega_radps):.1f} deg/s, round trip {rtt_ms:.1f} ms")
            execute(reply)
            if reply.action == pb.STOP:
                stub.Reset(pb.ResetRequest(session_id=sid), metadata=metadata, timeout=10)
    finally:
        stub.Close(pb.CloseRequest(session_id=sid), metadata=metadata, timeout=10)


if __name__ == "__main__":
    main()

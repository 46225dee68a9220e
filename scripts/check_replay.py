#!/usr/bin/env python3
"""Check Foxglove 3D replays (`navthinker eval --mcap DIR`) against Foxglove's
published protobuf schemas (the `foxglove-schemas-protobuf` package), not
against the descriptors the files carry.

    pip install mcap foxglove-schemas-protobuf
    python scripts/check_replay.py DIR [--expect-lookahead] [--serve] [--json]

For every `.mcap` under DIR (`--serve`: the session logs of `navthinker
serve --log-dir DIR`, which have no scene and no world frame):

* every protobuf channel's schema is `foxglove.<Name>` and the descriptor the
  file carries for it declares the same fields (names, numbers, types,
  labels, message types) as the published one, recursively;
* every message parses with the published class and serializes back to the
  very same bytes (nothing in it the schema does not define);
* the frames: every step has `world -> robotK` and `robotK -> robotK/camera`
  (a session: `robot -> robot/camera`) with unit quaternions; every entity
  and image names a known frame;
* every depth image is `32FC1`, `step = 4 * width`, `len(data) = step *
  height`, finite values, and has a calibration on its robot's calibration
  topic with the same frame, time and size;
* `/scene` holds triangles whose indices are in range; `/replay/step` is
  JSON; the `episode` metadata holds the record;
* with --expect-lookahead, `/predicted/humans` and `/lookahead` are present.

Prints one line per file (or a JSON summary) and exits 1 on any failure.
"""

import argparse
import importlib
import json
import math
import pathlib
import struct
import sys

from google.protobuf import descriptor_pb2
from google.protobuf.message import DecodeError
from mcap.reader import make_reader


def official(name):
    """The published class of `foxglove.<Name>`."""
    short = name.split(".", 1)[1]
    mod = importlib.import_module(f"foxglove_schemas_protobuf.{short}_pb2")
    return getattr(mod, short)


def repeated(f):
    """Whether a published field is repeated (protobuf >= 6 has `is_repeated`, older ones `label`)."""
    if hasattr(f, "is_repeated"):
        return bool(f.is_repeated)
    return f.label == descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED


def fields_of(desc):
    return {f.name: (f.number, f.type, repeated(f), f.message_type.full_name if f.message_type else "", f.enum_type.full_name if f.enum_type else "") for f in desc.fields}


def embedded_fields(fds, full_name):
    """Fields of message `full_name` in a FileDescriptorSet, as `fields_of` gives them."""
    for f in fds.file:
        pkg = f.package

        def walk(msgs, prefix):
            for m in msgs:
                fq = f"{prefix}.{m.name}" if prefix else m.name
                if fq == full_name:
                    return m
                found = walk(m.nested_type, fq)
                if found is not None:
                    return found
            return None

        m = walk(f.message_type, pkg)
        if m is not None:
            rep = descriptor_pb2.FieldDescriptorProto.LABEL_REPEATED
            return {x.name: (x.number, x.type, x.label == rep, x.type_name.lstrip("."), "") for x in m.field}
    return None


def compare(fds, desc, seen, errors):
    """The embedded descriptor of `desc` and of every message type it uses."""
    if desc.full_name in seen:
        return
    seen.add(desc.full_name)
    ours = embedded_fields(fds, desc.full_name)
    if ours is None:
        errors.append(f"{desc.full_name}: not in the file's descriptor set")
        return
    theirs = fields_of(desc)
    for name, (num, typ, label, msg, enum) in theirs.items():
        o = ours.get(name)
        if o is None:
            errors.append(f"{desc.full_name}.{name}: missing from the file's descriptor")
            continue
        want = msg or enum
        if (o[0], o[1], o[2], o[3]) != (num, typ, label, want):
            errors.append(f"{desc.full_name}.{name}: file has {o[:4]}, published {(num, typ, label, want)}")
    for name in ours:
        if name not in theirs:
            errors.append(f"{desc.full_name}.{name}: not a field of the published schema")
    for f in desc.fields:
        if f.message_type is not None and f.message_type.full_name.startswith("foxglove."):
            compare(fds, f.message_type, seen, errors)


def unit(q):
    return abs(math.sqrt(q.x * q.x + q.y * q.y + q.z * q.z + q.w * q.w) - 1.0) < 1e-6


def check_file(path, expect_lookahead, serve=False):
    errors = []
    counts = {}
    frames = {"world"}
    tf_at = {}
    images = []
    calibrations = {}
    entities_frames = set()
    meta = {}
    checked_schemas = set()
    with open(path, "rb") as f:
        reader = make_reader(f)
        for m in reader.iter_metadata():
            meta[m.name] = dict(m.metadata)
    with open(path, "rb") as f:
        reader = make_reader(f)
        for schema, channel, message in reader.iter_messages():
            topic = channel.topic
            counts[topic] = counts.get(topic, 0) + 1
            if channel.message_encoding == "json":
                try:
                    json.loads(message.data)
                except ValueError as e:
                    errors.append(f"{topic}: not JSON ({e})")
                continue
            if channel.message_encoding != "protobuf" or schema is None or schema.encoding != "protobuf":
                errors.append(f"{topic}: encoding {channel.message_encoding!r}, schema {schema and schema.encoding!r}")
                continue
            if not schema.name.startswith("foxglove."):
                errors.append(f"{topic}: schema {schema.name} is not one of Foxglove's")
                continue
            cls = official(schema.name)
            if schema.name not in checked_schemas:
                checked_schemas.add(schema.name)
                fds = descriptor_pb2.FileDescriptorSet.FromString(schema.data)
                compare(fds, cls.DESCRIPTOR, set(), errors)
            try:
                msg = cls.FromString(message.data)
            except DecodeError as e:
                errors.append(f"{topic} at {message.log_time}: does not parse as the published {schema.name} ({e})")
                continue
            if msg.SerializeToString(deterministic=True) != message.data:
                errors.append(f"{topic} at {message.log_time}: does not serialize back to its bytes with the published schema")
            if schema.name == "foxglove.FrameTransform":
                if not (unit(msg.rotation)):
                    errors.append(f"{topic}: {msg.parent_frame_id} -> {msg.child_frame_id}: rotation not a unit quaternion")
                frames.add(msg.child_frame_id)
                tf_at.setdefault(message.log_time, set()).add((msg.parent_frame_id, msg.child_frame_id))
            elif schema.name == "foxglove.SceneUpdate":
                for e in msg.entities:
                    entities_frames.add(e.frame_id)
                    for t in e.triangles:
                        if len(t.indices) % 3 != 0 or any(i >= len(t.points) for i in t.indices):
                            errors.append(f"{topic}: entity {e.id}: triangle indices out of range")
            elif schema.name == "foxglove.RawImage":
                images.append((topic, message.log_time, msg))
            elif schema.name == "foxglove.CameraCalibration":
                calibrations[(topic, message.log_time)] = msg
    if serve:
        frames.add("robot")
        robots = ["robot"]
    else:
        robots = sorted({c for (p, c) in set().union(*tf_at.values()) if p == "world"}) if tf_at else []
    for t, pairs in tf_at.items():
        for r in robots:
            for need in ([] if serve else [("world", r)]) + [(r, f"{r}/camera")]:
                if need not in pairs:
                    errors.append(f"/tf at {t}: no {need[0]} -> {need[1]}")
    for fr in entities_frames:
        if fr not in frames:
            errors.append(f"scene entity in unknown frame {fr}")
    for topic, t, img in images:
        if img.encoding != "32FC1" or img.step != 4 * img.width or len(img.data) != img.step * img.height:
            errors.append(f"{topic} at {t}: {img.encoding} {img.width}x{img.height} step {img.step}, {len(img.data)} bytes")
            continue
        vals = struct.unpack(f"<{img.width * img.height}f", img.data)
        if not all(math.isfinite(v) and v >= 0 for v in vals):
            errors.append(f"{topic} at {t}: depth not finite and >= 0")
        if img.frame_id not in frames:
            errors.append(f"{topic} at {t}: unknown frame {img.frame_id}")
        cal = calibrations.get((topic.rsplit("/", 1)[0] + "/calibration", t))
        if cal is None:
            errors.append(f"{topic} at {t}: no calibration")
        elif (cal.frame_id, cal.width, cal.height) != (img.frame_id, img.width, img.height) or len(cal.K) != 9 or len(cal.P) != 12:
            errors.append(f"{topic} at {t}: calibration {cal.frame_id} {cal.width}x{cal.height} does not match")
    if serve:
        need = ["/tf", "/robot/depth", "/robot/calibration", "/robot/goal", "/serve/act", "/serve/session"]
    else:
        need = ["/scene", "/scene/cutaway", "/tf", "/robots", "/humans", "/replay/step"]
    need += ["/predicted/humans", "/lookahead"] if expect_lookahead else []
    for topic in need:
        if not counts.get(topic):
            errors.append(f"no {topic} messages")
    if not any(k.endswith("/depth") for k in counts):
        errors.append("no depth images")
    ep = meta.get("episode", {})
    if not serve:
        try:
            json.loads(ep.get("record", ""))
        except ValueError:
            errors.append("the `episode` metadata has no record")
    return {"file": str(path), "ok": not errors, "errors": errors[:20], "topics": counts, "frames": sorted(frames), "schemas": sorted(checked_schemas), "episode_id": ep.get("episode_id"), "agent": ep.get("agent")}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dir", type=pathlib.Path)
    ap.add_argument("--expect-lookahead", action="store_true")
    ap.add_argument("--serve", action="store_true", help="served sessions' logs")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    files = sorted(a.dir.rglob("*.mcap")) if a.dir.is_dir() else [a.dir]
    if not files:
        print(f"{a.dir}: no .mcap files", file=sys.stderr)
        return 1
    results = [check_file(f, a.expect_lookahead, a.serve) for f in files]
    if a.json:
        print(json.dumps({"files": len(results), "ok": all(r["ok"] for r in results), "results": results}))
    else:
        for r in results:
            status = "ok" if r["ok"] else "FAILED"
            print(f"{status}  {r['file']}: {sum(r['topics'].values())} messages on {len(r['topics'])} topics, schemas {', '.join(r['schemas'])}")
            for e in r["errors"]:
                print(f"    {e}")
    return 0 if all(r["ok"] for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())

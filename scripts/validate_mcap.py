#!/usr/bin/env python3
"""Read a run's MCAP files with the official `mcap` reader (pip install mcap),
validating every CRC: metrics.mcap (all messages decoded as JSON) and each
checkpoint (attachments and the `resume` metadata record).

    python3 scripts/validate_mcap.py runs/NAME
"""
import json
import pathlib
import sys

from mcap.reader import make_reader


def check(path):
    with open(path, "rb") as f:
        r = make_reader(f, validate_crcs=True)
        summary = r.get_summary()
        topics = {}
        for schema, channel, message in r.iter_messages():
            json.loads(message.data)
            topics[channel.topic] = topics.get(channel.topic, 0) + 1
        attachments = [(a.name, len(a.data)) for a in r.iter_attachments()]
        metadata = {m.name: sorted(m.metadata) for m in r.iter_metadata()}
    print(f"{path}: {sum(topics.values())} messages {topics}, attachments {attachments}, metadata {metadata}, "
          f"{summary.statistics.message_count if summary and summary.statistics else 0} in statistics")


def main():
    run = pathlib.Path(sys.argv[1])
    check(run / "metrics.mcap")
    for ck in sorted((run / "checkpoints").glob("ckpt-*.mcap")):
        check(ck)


if __name__ == "__main__":
    main()

#!/usr/bin/env node
// Reads an MCAP log with Foxglove's TypeScript reader (@mcap/core's McapIndexedReader, the reader behind Foxglove
// and Lichtblick) and prints what it read as one JSON object, for tests/test_ts_reader.py.
//
//   node read_log.js LOG.mcap [QUERY_JSON]
//
// QUERY_JSON (optional): {"topics": ["/fmu/table"], "start": "<ns>", "end": "<ns>"}: a topic + time-window read
// (bounds inclusive), done forwards and in reverse.
//
// Every read is made with CRC validation on. For each read the output holds the message count, per channel id
// the count and a digest (the sum mod 2^64 of the first 8 bytes, little-endian, of SHA-256(log time as u64 LE ||
// sequence as u32 LE || data) over its messages: independent of the order, so the reader's order is checked
// separately), and whether log times came in order (non-decreasing forwards, non-increasing in reverse).
// Exit 0 with the JSON on stdout, 1 with the error on stderr.
"use strict";

const fs = require("fs");
const crypto = require("crypto");
const { McapIndexedReader } = require("@mcap/core");
const zstd = require("@foxglove/wasm-zstd");

const MASK = (1n << 64n) - 1n;

function fileReadable(fh) {
  return {
    async size() {
      return BigInt((await fh.stat()).size);
    },
    async read(offset, size) {
      if (size > BigInt(Number.MAX_SAFE_INTEGER) || offset > BigInt(Number.MAX_SAFE_INTEGER)) {
        throw new Error(`read too large: ${size} bytes at ${offset}`);
      }
      const buf = Buffer.alloc(Number(size));
      const { bytesRead } = await fh.read(buf, 0, buf.length, Number(offset));
      if (bytesRead !== buf.length) {
        throw new Error(`short read: ${bytesRead} of ${buf.length} bytes at ${offset}`);
      }
      return buf;
    },
  };
}

function digestOf(message) {
  const head = Buffer.alloc(12);
  head.writeBigUInt64LE(message.logTime, 0);
  head.writeUInt32LE(message.sequence, 8);
  const h = crypto.createHash("sha256").update(head).update(message.data).digest();
  return h.readBigUInt64LE(0);
}

async function collect(reader, args) {
  const perChannel = new Map();
  let count = 0;
  let ordered = true;
  let last = null;
  for await (const message of reader.readMessages({ ...args, validateCrcs: true })) {
    count += 1;
    if (last !== null && (args.reverse ? message.logTime > last : message.logTime < last)) {
      ordered = false;
    }
    last = message.logTime;
    let entry = perChannel.get(message.channelId);
    if (entry === undefined) {
      entry = { count: 0, digest: 0n };
      perChannel.set(message.channelId, entry);
    }
    entry.count += 1;
    entry.digest = (entry.digest + digestOf(message)) & MASK;
  }
  const channels = {};
  for (const [id, entry] of perChannel) {
    channels[id] = { count: entry.count, digest: entry.digest.toString() };
  }
  return { count, ordered, channels };
}

async function main() {
  const [path, queryText] = process.argv.slice(2);
  if (!path) {
    throw new Error("usage: node read_log.js LOG.mcap [QUERY_JSON]");
  }
  await zstd.isLoaded;
  const fh = await fs.promises.open(path, "r");
  try {
    const reader = await McapIndexedReader.Initialize({
      readable: fileReadable(fh),
      decompressHandlers: {
        zstd: (buffer, decompressedSize) => zstd.decompress(buffer, Number(decompressedSize)),
      },
    });
    const out = {
      library: JSON.parse(fs.readFileSync(require("path").join(__dirname, "node_modules", "@mcap", "core",
        "package.json"))).version,
      channels: {},
      statistics: null,
      chunks: reader.chunkIndexes.length,
      chunksWithMessageIndexes: reader.chunkIndexes.filter((c) => c.messageIndexLength > 0n).length,
    };
    for (const [id, channel] of reader.channelsById) {
      out.channels[id] = channel.topic;
    }
    if (reader.statistics) {
      const counts = {};
      for (const [id, n] of reader.statistics.channelMessageCounts) {
        counts[id] = Number(n);
      }
      out.statistics = { messageCount: Number(reader.statistics.messageCount), channelMessageCounts: counts };
    }
    out.full = await collect(reader, {});
    out.reverse = await collect(reader, { reverse: true });
    if (queryText) {
      const q = JSON.parse(queryText);
      const args = { topics: q.topics, startTime: BigInt(q.start), endTime: BigInt(q.end) };
      out.window = await collect(reader, args);
      out.windowReverse = await collect(reader, { ...args, reverse: true });
    }
    process.stdout.write(JSON.stringify(out) + "\n");
  } finally {
    await fh.close();
  }
}

main().catch((err) => {
  process.stderr.write(`${err && err.stack ? err.stack : err}\n`);
  process.exit(1);
});

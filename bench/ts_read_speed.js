#!/usr/bin/env node
// How fast Foxglove's TypeScript reader (@mcap/core's McapIndexedReader, with @foxglove/wasm-zstd and
// @foxglove/wasm-lz4 as Foxglove uses them) reads a log: for bench/layout_bench.py.
//
//   node bench/ts_read_speed.js LOG.mcap TOPIC WINDOW_NS
//
// Resolves its packages from tests/ts_reader/node_modules (`npm ci` there). Times, each as wall and CPU
// seconds: opening the file (summary, indexes), a full forward read of every message (CRCs validated), and five
// topic + time-window reads of WINDOW_NS nanoseconds each, at 10, 30, 50, 70 and 90 % of the log (what a Foxglove
// panel does when it seeks), forwards, timed together. Prints one JSON object.
"use strict";

const path = require("path");
const fs = require("fs");
const modules = path.join(__dirname, "..", "tests", "ts_reader", "node_modules");
const { McapIndexedReader } = require(path.join(modules, "@mcap", "core"));
const zstd = require(path.join(modules, "@foxglove", "wasm-zstd"));
const lz4 = require(path.join(modules, "@foxglove", "wasm-lz4"));

function fileReadable(fh) {
  return {
    async size() {
      return BigInt((await fh.stat()).size);
    },
    async read(offset, size) {
      const buf = Buffer.alloc(Number(size));
      const { bytesRead } = await fh.read(buf, 0, buf.length, Number(offset));
      if (bytesRead !== buf.length) {
        throw new Error(`short read: ${bytesRead} of ${buf.length} bytes at ${offset}`);
      }
      return buf;
    },
  };
}

async function timed(fn) {
  const c0 = process.cpuUsage();
  const t0 = process.hrtime.bigint();
  const value = await fn();
  const wall = Number(process.hrtime.bigint() - t0) / 1e9;
  const c = process.cpuUsage(c0);
  return { value, wall_s: wall, cpu_s: (c.user + c.system) / 1e6 };
}

async function readAll(reader, args) {
  let count = 0;
  let bytes = 0;
  for await (const message of reader.readMessages({ ...args, validateCrcs: true })) {
    count += 1;
    bytes += message.data.byteLength;
  }
  return { count, bytes };
}

async function main() {
  const [file, topic, windowNs] = process.argv.slice(2);
  if (!file || !topic || !windowNs) {
    throw new Error("usage: node ts_read_speed.js LOG.mcap TOPIC WINDOW_NS");
  }
  await zstd.isLoaded;
  await lz4.isLoaded;
  const fh = await fs.promises.open(file, "r");
  try {
    const open = await timed(() => McapIndexedReader.Initialize({
      readable: fileReadable(fh),
      decompressHandlers: {
        zstd: (buffer, size) => zstd.decompress(buffer, Number(size)),
        lz4: (buffer, size) => lz4(buffer, Number(size)),   // the module is the decompress function
      },
    }));
    const reader = open.value;
    const start = reader.statistics.messageStartTime;
    const span = reader.statistics.messageEndTime - start - BigInt(windowNs);
    const full = await timed(() => readAll(reader, {}));
    const window = await timed(async () => {   // windows starting at 10 %, 30 %, 50 %, 70 %, 90 % of the log
      const total = { count: 0, bytes: 0 };
      for (const f of [1n, 3n, 5n, 7n, 9n]) {
        const t0 = start + (span * f) / 10n;
        const r = await readAll(reader, { topics: [topic], startTime: t0, endTime: t0 + BigInt(windowNs) });
        total.count += r.count;
        total.bytes += r.bytes;
      }
      return total;
    });
    const out = {
      open: { wall_s: open.wall_s, cpu_s: open.cpu_s },
      full: { ...full.value, wall_s: full.wall_s, cpu_s: full.cpu_s },
      window: { ...window.value, wall_s: window.wall_s, cpu_s: window.cpu_s },
      chunks: reader.chunkIndexes.length,
    };
    process.stdout.write(JSON.stringify(out) + "\n");
  } finally {
    await fh.close();
  }
}

main().catch((err) => {
  process.stderr.write(`${err && err.stack ? err.stack : err}\n`);
  process.exit(1);
});

// Read an MCAP file with Foxglove's indexed reader (@mcap/core McapIndexedReader), as
// Foxglove and Lichtblick open a file that has a summary, and print what it read as JSON:
//
//   node read_mcap.mjs FILE [START_NS END_NS]
//
// {"profile", "library", "messages": {topic: count}, "cdr": messages starting with the CDR
//  header, "ordered": log times never going back, "first_ns", "last_ns",
//  "window": {topic: count} of a second read between START_NS and END_NS (inclusive)}
// Exit status 1 with the reader's error on stderr if it cannot read the file.
import { open } from "node:fs/promises";
import { McapIndexedReader } from "@mcap/core";
import { decompress } from "fzstd";

const [file, start, end] = process.argv.slice(2);
if (!file) {
  process.stderr.write("usage: node read_mcap.mjs FILE [START_NS END_NS]\n");
  process.exit(2);
}

const handle = await open(file, "r");
const readable = {
  size: async () => BigInt((await handle.stat()).size),
  read: async (offset, size) => {
    const buf = new Uint8Array(Number(size));
    const { bytesRead } = await handle.read(buf, 0, buf.length, Number(offset));
    return buf.subarray(0, bytesRead);
  },
};

const reader = await McapIndexedReader.Initialize({
  readable,
  decompressHandlers: {
    zstd: (data, size) => decompress(data, new Uint8Array(Number(size))),
  },
});

async function count(options) {
  const out = {};
  let cdr = 0;
  let ordered = true;
  let last = -1n;
  let first = null;
  for await (const m of reader.readMessages(options)) {
    const topic = reader.channelsById.get(m.channelId).topic;
    out[topic] = (out[topic] ?? 0) + 1;
    if (m.data[0] === 0 && m.data[1] === 1 && m.data[2] === 0 && m.data[3] === 0) cdr += 1;
    if (m.logTime < last) ordered = false;
    if (first === null) first = m.logTime;
    last = m.logTime;
  }
  return { out, cdr, ordered, first, last };
}

const all = await count({});
const result = {
  profile: reader.header.profile,
  library: reader.header.library,
  messages: all.out,
  cdr: all.cdr,
  ordered: all.ordered,
  first_ns: String(all.first),
  last_ns: String(all.last),
};
if (start !== undefined) {
  result.window = (await count({ startTime: BigInt(start), endTime: BigInt(end) })).out;
}
await handle.close();
process.stdout.write(JSON.stringify(result) + "\n");

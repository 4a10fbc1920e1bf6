// The stock Foxglove WebSocket client on a tdarc-hil live server: node live_client.mjs URL OUT.json
//
// @foxglove/ws-protocol's FoxgloveClient (it offers the subprotocol foxglove.websocket.v1, as
// Lichtblick does) subscribes to every advertised channel, and decodes each message as the
// Foxglove app does: ROS 2 CDR with @foxglove/rosmsg2-serialization's reader on the channel's
// ros2msg schema, JSON with JSON.parse. Prints "subscribed N" once subscribed; when the server
// closes the connection it writes, per topic, every message's log time, payload (base64) and
// decoded value to OUT.json, and prints one line per topic with the count.
import { writeFileSync } from "node:fs";

import rosmsg from "@foxglove/rosmsg";
import serialization from "@foxglove/rosmsg2-serialization";
import wsProtocol from "@foxglove/ws-protocol";
import WebSocket from "ws";

// CommonJS packages: their named exports through the default one
const { parse } = rosmsg;
const { MessageReader } = serialization;
const { FoxgloveClient } = wsProtocol;

const [url, out] = process.argv.slice(2);
if (!url || !out) {
  console.error("usage: node live_client.mjs URL OUT.json");
  process.exit(2);
}

const ws = new WebSocket(url, [FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const topicOf = new Map();
const decoderOf = new Map();
const got = {};
const text = new TextDecoder();
let serverInfo = null;
let channels = [];

function plain(value) {
  // int64 fields decode to BigInt, which JSON cannot hold: as a string, exact
  // typed arrays (a sequence of a primitive type) as plain arrays: JSON would make them objects
  const scalar = (v) => (typeof v === "bigint" ? v.toString() : v);
  return JSON.parse(JSON.stringify(value, (_k, v) =>
    ArrayBuffer.isView(v) ? Array.from(v, scalar) : scalar(v)));
}

client.on("serverInfo", (info) => {
  serverInfo = info;
});
client.on("advertise", (advertised) => {
  channels = channels.concat(advertised);
  for (const ch of advertised) {
    if (ch.encoding === "cdr" && ch.schemaEncoding === "ros2msg") {
      const reader = new MessageReader(parse(ch.schema, { ros2: true }));
      decoderOf.set(ch.id, (bytes) => plain(reader.readMessage(bytes)));
    } else if (ch.encoding === "json") {
      decoderOf.set(ch.id, (bytes) => JSON.parse(text.decode(bytes)));
    } else {
      throw new Error(`channel ${ch.topic}: encoding ${ch.encoding} not expected`);
    }
    const sub = client.subscribe(ch.id);
    topicOf.set(sub, ch);
    got[ch.topic] = [];
  }
  console.log(`subscribed ${advertised.length} protocol=${ws.protocol}`);
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const ch = topicOf.get(subscriptionId);
  const bytes = new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
  got[ch.topic].push([
    timestamp.toString(),
    Buffer.from(bytes).toString("base64"),
    decoderOf.get(ch.id)(bytes),
  ]);
});
client.on("error", (err) => {
  console.error(`error: ${err?.message ?? err}`);
});
client.on("close", () => {
  writeFileSync(out, JSON.stringify({ serverInfo, protocol: ws.protocol, channels, got }));
  for (const [topic, msgs] of Object.entries(got)) {
    console.log(`${topic} ${msgs.length}`);
  }
  process.exit(0);
});

// A real Foxglove WebSocket client (@foxglove/ws-protocol over the `ws` package) driven by the
// viewer tests through JSON lines: node client.js ws://127.0.0.1:PORT
//
// stdin, one command per line:
//   {"op": "subscribe", "topics": ["hpr/r1/io/wheels", ...]}   subscribe to advertised topics (now and later)
//   {"op": "subscribe_all", "count_only": true}                 every topic, now and later; count_only: no
//                                                               message events, {"op": "stats"} prints the counts
//   {"op": "call", "service": "NAME", "request": {...}, "id": N}  call a service (JSON request)
//   {"op": "graph"}                                             subscribe to connection graph updates
//   {"op": "playback", "command": "play"|"pause", "speed": 1.0, "seek": NS|null, "id": "r1"}
//       a PlaybackControlRequest (binary opcode 0x03 of the Foxglove WebSocket protocol, which this
//       version of @foxglove/ws-protocol does not send itself); the server's PlaybackState frames
//       (opcode 0x05) come back as {"ev": "playback", "status", "currentTime", "speed", "didSeek", "id"}
//   {"op": "close"}
// stdout, one event per line: {"ev": "open"}, {"ev": "serverInfo", ...}, {"ev": "advertise", "channels": [...]},
//   {"ev": "services", "services": [...]}, {"ev": "message", "topic", "logTime", "data" (json) or "base64"},
//   {"ev": "response", "id", "data"}, {"ev": "failure", "id", "message"}, {"ev": "graph", ...},
//   {"ev": "close", "code"}, {"ev": "error", "message"}
"use strict";

const readline = require("readline");
const WebSocket = require("ws");
const { FoxgloveClient } = require("@foxglove/ws-protocol");

const url = process.argv[2];
if (!url) {
  process.stderr.write("usage: node client.js ws://HOST:PORT\n");
  process.exit(2);
}
// foxglove-sdk's server speaks the subprotocol foxglove.sdk.v1; offer it with the classic name
const ws = new WebSocket(url, ["foxglove.sdk.v1", FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const out = (obj) => process.stdout.write(JSON.stringify(obj) + "\n");
const decoder = new TextDecoder();

const channels = new Map(); // channel id -> channel
const byTopic = new Map(); // topic -> channel id
const subscriptions = new Map(); // subscription id -> topic
const wanted = new Set();
const subscribed = new Set();
const services = new Map(); // name -> service id
const calls = new Map(); // call id -> request id
let all = false;
let countOnly = false;
const counts = {}; // topic -> messages received (count_only)
let totalBytes = 0;

function trySubscribe() {
  if (all) for (const topic of byTopic.keys()) wanted.add(topic);
  for (const topic of wanted) {
    const id = byTopic.get(topic);
    if (id !== undefined && !subscribed.has(topic)) {
      subscriptions.set(client.subscribe(id), topic);
      subscribed.add(topic);
    }
  }
}

client.on("open", () => out({ ev: "open", protocol: ws.protocol }));
const PLAYBACK_STATUS = ["playing", "paused", "buffering", "ended"];
ws.on("message", (raw, isBinary) => { // PlaybackState: u8 status, u64 time, f32 speed, u8 did_seek, u32 len, id
  if (!isBinary) return;
  const data = Buffer.from(raw instanceof ArrayBuffer ? new Uint8Array(raw) : raw); // binaryType "arraybuffer"
  if (data.length < 19 || data[0] !== 0x05) return;
  const idLen = data.readUInt32LE(15);
  out({ ev: "playback", status: PLAYBACK_STATUS[data[1]], currentTime: data.readBigUInt64LE(2).toString(),
    speed: data.readFloatLE(10), didSeek: data[14] !== 0, id: data.subarray(19, 19 + idLen).toString() });
});
client.on("error", (err) => {
  const message = String(err && err.message ? err.message : err);
  if (!message.includes("opcode in binary message: 5")) out({ ev: "error", message }); // PlaybackState: above
});
client.on("close", (event) => {
  out({ ev: "close", code: event && event.code });
  process.exit(0);
});
client.on("serverInfo", (info) => out({ ev: "serverInfo", name: info.name, capabilities: info.capabilities,
  supportedEncodings: info.supportedEncodings }));
client.on("advertise", (list) => {
  for (const ch of list) {
    channels.set(ch.id, ch);
    byTopic.set(ch.topic, ch.id);
  }
  out({ ev: "advertise", channels: list.map((c) => ({ id: c.id, topic: c.topic, encoding: c.encoding,
    schemaName: c.schemaName, schemaEncoding: c.schemaEncoding, schema: c.schema })) });
  trySubscribe();
});
client.on("unadvertise", (ids) => out({ ev: "unadvertise", ids }));
client.on("advertiseServices", (list) => {
  for (const s of list) services.set(s.name, s.id);
  out({ ev: "services", services: list.map((s) => ({ id: s.id, name: s.name, type: s.type })) });
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const topic = subscriptions.get(subscriptionId);
  if (countOnly) {
    counts[topic] = (counts[topic] || 0) + 1;
    totalBytes += data.byteLength;
    return;
  }
  const channel = channels.get(byTopic.get(topic));
  const bytes = Buffer.from(data.buffer, data.byteOffset, data.byteLength);
  if (channel && channel.encoding === "json") {
    out({ ev: "message", topic, logTime: timestamp.toString(), data: JSON.parse(decoder.decode(data)) });
  } else { // protobuf (the derived Foxglove schemas): the test decodes it
    out({ ev: "message", topic, logTime: timestamp.toString(), base64: bytes.toString("base64") });
  }
});
client.on("serviceCallResponse", (resp) => {
  out({ ev: "response", id: calls.get(resp.callId), data: JSON.parse(decoder.decode(resp.data)) });
});
client.on("serviceCallFailure", (f) => out({ ev: "failure", id: calls.get(f.callId), message: f.message }));
client.on("connectionGraphUpdate", (g) => out({ ev: "graph", publishedTopics: g.publishedTopics,
  subscribedTopics: g.subscribedTopics, advertisedServices: g.advertisedServices }));

let nextCall = 1;
readline.createInterface({ input: process.stdin }).on("line", (line) => {
  if (!line.trim()) return;
  const cmd = JSON.parse(line);
  if (cmd.op === "subscribe") {
    for (const t of cmd.topics) wanted.add(t);
    trySubscribe();
  } else if (cmd.op === "subscribe_all") {
    all = true;
    countOnly = !!cmd.count_only;
    trySubscribe();
  } else if (cmd.op === "stats") {
    out({ ev: "stats", counts, bytes: totalBytes });
  } else if (cmd.op === "call") {
    const serviceId = services.get(cmd.service);
    if (serviceId === undefined) {
      out({ ev: "failure", id: cmd.id, message: `no service ${cmd.service}` });
      return;
    }
    const callId = nextCall++;
    calls.set(callId, cmd.id);
    client.sendServiceCallRequest({ serviceId, callId, encoding: "json",
      data: new TextEncoder().encode(JSON.stringify(cmd.request)) });
  } else if (cmd.op === "playback") {
    const id = Buffer.from(cmd.id || "");
    const frame = Buffer.alloc(1 + 1 + 4 + 1 + 8 + 4 + id.length);
    frame.writeUInt8(0x03, 0);
    frame.writeUInt8(cmd.command === "pause" ? 1 : 0, 1);
    frame.writeFloatLE(cmd.speed || 1.0, 2);
    frame.writeUInt8(cmd.seek === undefined || cmd.seek === null ? 0 : 1, 6);
    frame.writeBigUInt64LE(BigInt(cmd.seek || 0), 7);
    frame.writeUInt32LE(id.length, 15);
    id.copy(frame, 19);
    ws.send(frame);
  } else if (cmd.op === "graph") {
    client.subscribeConnectionGraph();
  } else if (cmd.op === "close") {
    client.close();
  }
}).on("close", () => client.close());

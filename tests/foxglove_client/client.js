// A real Foxglove WebSocket client (@foxglove/ws-protocol over the `ws` package) driven by the
// viewer tests through JSON lines: node client.js ws://127.0.0.1:PORT
//
// stdin, one command per line:
//   {"op": "subscribe", "topics": ["hpr/r1/io/wheels", ...]}   subscribe to advertised topics (now and later)
//   {"op": "call", "service": "NAME", "request": {...}, "id": N}  call a service (JSON request)
//   {"op": "graph"}                                             subscribe to connection graph updates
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

function trySubscribe() {
  for (const topic of wanted) {
    const id = byTopic.get(topic);
    if (id !== undefined && !subscribed.has(topic)) {
      subscriptions.set(client.subscribe(id), topic);
      subscribed.add(topic);
    }
  }
}

client.on("open", () => out({ ev: "open", protocol: ws.protocol }));
client.on("error", (err) => out({ ev: "error", message: String(err && err.message ? err.message : err) }));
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
  } else if (cmd.op === "graph") {
    client.subscribeConnectionGraph();
  } else if (cmd.op === "close") {
    client.close();
  }
}).on("close", () => client.close());

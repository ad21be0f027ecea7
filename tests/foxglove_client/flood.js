// The viewer flood of benchmarks/viewer.py --flood, from real Foxglove WebSocket clients (@foxglove/ws-protocol):
//   node flood.js ws://127.0.0.1:PORT CLIENTS SUBSCRIPTIONS CALLS CALL_BYTES SERVICE PERIOD_MS
// opens CLIENTS connections, each subscribing to its first SUBSCRIPTIONS advertised channels (messages
// counted, not parsed), then fires CALLS service calls of CALL_BYTES bytes each at SERVICE, all at once,
// spread over the clients, and again every PERIOD_MS (0: once). Prints one JSON line per second:
// {"clients", "messages", "responses", "failures", "calls_sent"}.
"use strict";

const WebSocket = require("ws");
const { FoxgloveClient } = require("@foxglove/ws-protocol");

const [url, nClients, nSubs, nCalls, callBytes, serviceName, periodMs] = process.argv.slice(2);
const stats = { clients: 0, messages: 0, responses: 0, failures: 0, calls_sent: 0 };
const clients = [];
let fired = false;

const payload = new TextEncoder().encode(JSON.stringify({ pad: "x".repeat(Math.max(0, Number(callBytes) - 20)) }));
let nextCall = 1;

function burst() {
  for (let i = 0; i < Number(nCalls); i++) {
    const c = clients[i % clients.length];
    c.client.sendServiceCallRequest({ serviceId: c.serviceId, callId: nextCall++, encoding: "json", data: payload });
    stats.calls_sent++;
  }
}

function fire() {
  if (fired || clients.some((c) => c.serviceId === undefined || !c.subscribedAll)) return;
  fired = true;
  burst();
  if (Number(periodMs) > 0) setInterval(burst, Number(periodMs));
}

for (let i = 0; i < Number(nClients); i++) {
  const ws = new WebSocket(url, ["foxglove.sdk.v1", FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
  const client = new FoxgloveClient({ ws });
  const entry = { client, serviceId: undefined, subscribedAll: false, subs: 0 };
  clients.push(entry);
  client.on("open", () => { stats.clients++; });
  client.on("error", () => {});
  client.on("advertise", (list) => {
    for (const ch of list) {
      if (entry.subs < Number(nSubs)) {
        client.subscribe(ch.id);
        entry.subs++;
      }
    }
    entry.subscribedAll = entry.subs >= Math.min(Number(nSubs), 1);
    fire();
  });
  client.on("advertiseServices", (list) => {
    for (const s of list) if (s.name === serviceName) entry.serviceId = s.id;
    fire();
  });
  client.on("message", () => { stats.messages++; });
  client.on("serviceCallResponse", () => { stats.responses++; });
  client.on("serviceCallFailure", () => { stats.failures++; });
}
setInterval(() => process.stdout.write(JSON.stringify(stats) + "\n"), 1000);

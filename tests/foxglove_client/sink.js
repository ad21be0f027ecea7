// The floor of benchmarks/viewer.py --flood: the flood's bytes without any viewer behind them.
//   node sink.js PORT                       a WebSocket server that reads every frame and drops it
//   node sink.js PORT CLIENTS CALLS BYTES PERIOD_MS
//                                           and, in the same process, CLIENTS connections sending CALLS
//                                           binary frames of BYTES every PERIOD_MS (as flood.js's calls)
// Prints one JSON line per second: {"frames", "bytes"} received.
"use strict";

const WebSocket = require("ws");

const [port, nClients, nCalls, callBytes, periodMs] = process.argv.slice(2).map(Number);
const stats = { frames: 0, bytes: 0, clients: 0 };
const server = new WebSocket.Server({ host: "127.0.0.1", port, maxPayload: 64 << 20 });
server.on("connection", (ws) => {
  ws.on("message", (data) => { stats.frames++; stats.bytes += data.length; });
});
server.on("listening", () => {
  if (!nClients) return;
  const frame = Buffer.alloc(callBytes, 120);
  const clients = [];
  for (let i = 0; i < nClients; i++) {
    const ws = new WebSocket(`ws://127.0.0.1:${port}`);
    ws.on("open", () => {
      stats.clients++;
      if (stats.clients === nClients) {
        const burst = () => { for (let k = 0; k < nCalls; k++) clients[k % nClients].send(frame); };
        burst();
        if (periodMs > 0) setInterval(burst, periodMs);
      }
    });
    clients.push(ws);
  }
});
setInterval(() => process.stdout.write(JSON.stringify(stats) + "\n"), 1000);

// Reads an MCAP file with the official TypeScript reader (@mcap/core, zstd chunks through
// @foxglove/wasm-zstd, as Foxglove itself decompresses them) and prints one JSON object:
// {"channels": {topic: {"schema": name, "encoding": message encoding, "messages": n}}, "messages": n}.
// Usage: node mcap_read.js FILE.mcap   (tests/test_recorder_foxglove.py)
"use strict";
const fs = require("fs");
const { McapStreamReader } = require("@mcap/core");
const zstd = require("@foxglove/wasm-zstd");

async function main() {
  await zstd.isLoaded;
  const reader = new McapStreamReader({
    validateCrcs: true,
    decompressHandlers: { zstd: (data, size) => zstd.decompress(data, Number(size)) },
  });
  reader.append(fs.readFileSync(process.argv[2]));
  const schemas = new Map();
  const channels = new Map();
  const out = { channels: {}, messages: 0 };
  for (let rec; (rec = reader.nextRecord()) !== undefined; ) {
    if (rec.type === "Schema") schemas.set(rec.id, rec.name);
    else if (rec.type === "Channel") {
      channels.set(rec.id, rec.topic); // again in the summary section: counted once
      out.channels[rec.topic] ??= { schema: schemas.get(rec.schemaId) ?? "", encoding: rec.messageEncoding, messages: 0 };
    } else if (rec.type === "Message") {
      out.channels[channels.get(rec.channelId)].messages += 1;
      out.messages += 1;
    }
  }
  if (!reader.done()) throw new Error("the file ended inside a record");
  process.stdout.write(JSON.stringify(out) + "\n");
}

main().catch((err) => {
  process.stderr.write(`mcap_read: ${err.stack || err}\n`);
  process.exit(1);
});

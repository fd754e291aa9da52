// Reads an MCAP file with the TypeScript reference implementation (@mcap/core) and prints a JSON
// summary, so the Python tests can check our recordings against an independent reader.
// Two passes: the indexed reader (summary, chunk and message indexes) and the stream reader
// (every record in file order, which is what a damaged-file tool would see).
import { open, readFile } from "node:fs/promises";
import { McapStreamReader } from "@mcap/core";
import { decompressHandlers, indexedReader } from "./mcap_file.mjs";

async function indexed(path) {
  const handle = await open(path, "r");
  try {
    const reader = await indexedReader(handle);
    const channels = {};
    for (const [id, channel] of reader.channelsById) {
      const schema = reader.schemasById.get(channel.schemaId);
      channels[channel.topic] = {
        id, messageEncoding: channel.messageEncoding,
        schemaName: schema ? schema.name : null, schemaEncoding: schema ? schema.encoding : null,
        count: 0, badJson: 0,
      };
    }
    const byId = new Map([...reader.channelsById].map(([id, c]) => [id, channels[c.topic]]));
    const decoder = new TextDecoder();
    for await (const message of reader.readMessages()) {
      const entry = byId.get(message.channelId);
      entry.count += 1;
      try { JSON.parse(decoder.decode(message.data)); } catch { entry.badJson += 1; }
    }
    const statistics = reader.statistics
      ? { messageCount: Number(reader.statistics.messageCount),
          channelMessageCounts: Object.fromEntries([...reader.statistics.channelMessageCounts]
            .map(([id, n]) => [reader.channelsById.get(id).topic, Number(n)])) }
      : null;
    return { channels, statistics, chunks: reader.chunkIndexes.length,
             metadata: [...reader.metadataIndexes].map((m) => m.name) };
  } finally {
    await handle.close();
  }
}

async function streamed(path) {
  const reader = new McapStreamReader({ decompressHandlers, validateCrcs: true });
  reader.append(await readFile(path));
  const topics = new Map();
  const perChannel = {};
  let footer = false;
  let record;
  while ((record = reader.nextRecord()) !== undefined) {
    if (record.type === "Channel") topics.set(record.id, record.topic);
    if (record.type === "Footer") footer = true;
    if (record.type === "Message") {
      const topic = topics.get(record.channelId);
      const entry = (perChannel[topic] ??= { count: 0, logTimeNonDecreasing: true, last: -1n });
      if (record.logTime < entry.last) entry.logTimeNonDecreasing = false;
      entry.last = record.logTime;
      entry.count += 1;
    }
  }
  for (const entry of Object.values(perChannel)) delete entry.last;
  return { footer, done: reader.done(), perChannel };
}

const path = process.argv[2];
const result = { indexed: await indexed(path), streamed: await streamed(path) };
process.stdout.write(JSON.stringify(result));

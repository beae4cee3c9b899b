// Read navlearn recordings as Foxglove does: @mcap/core's McapIndexedReader (which needs
// the summary and every chunk's message indexes), @mcap/support's decompressors, and
// protobufjs types built from the schemas embedded in the file (no .proto, no navlearn).
//
//   node read_indexed.mjs REC.mcap [REC2.mcap ...]
//
// Prints one JSON object per file, one per line: message counts per topic and, per
// topic, the decoded fields the Python test compares with navlearn's reader, in
// log-time order. Exits 1 with one line on stderr when a file cannot be read.
import { McapIndexedReader } from "@mcap/core";
import { FileHandleReadable } from "@mcap/nodejs";
import { loadDecompressHandlers } from "@mcap/support";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";
import { open } from "node:fs/promises";

// uint64 seeds as strings (a JS number holds 53 bits); enums by name, as SPEC 5 names them
const DECODE = { enums: String, longs: String, defaults: true };

async function readOne(path, decompressHandlers) {
  const handle = await open(path, "r");
  try {
    const reader = await McapIndexedReader.Initialize({
      readable: new FileHandleReadable(handle),
      decompressHandlers,
    });
    const types = new Map(); // schema id -> protobufjs Type
    for (const [id, schema] of reader.schemasById) {
      if (schema.encoding !== "protobuf") throw new Error(`schema ${schema.name}: ${schema.encoding}`);
      const set = descriptor.FileDescriptorSet.decode(schema.data);
      types.set(id, protobuf.Root.fromDescriptor(set).lookupType(schema.name));
    }
    const counts = {};
    const topics = {};
    for await (const msg of reader.readMessages()) {
      const channel = reader.channelsById.get(msg.channelId);
      const type = types.get(channel.schemaId);
      const obj = type.toObject(type.decode(msg.data), DECODE);
      counts[channel.topic] = (counts[channel.topic] ?? 0) + 1;
      (topics[channel.topic] ??= []).push(pick(channel.topic, obj, msg.logTime));
    }
    return {
      file: path,
      counts,
      statistics: Number(reader.statistics?.messageCount ?? -1),
      chunks: reader.chunkIndexes.length,
      attachments: reader.attachmentIndexes.map((a) => a.name),
      metadata: reader.metadataIndexes.map((m) => m.name),
      topics,
    };
  } finally {
    await handle.close();
  }
}

// a field by its .proto name, whichever case protobufjs gave it (next_state or nextState)
function get(o, name) {
  if (name in o) return o[name];
  const camel = name.replace(/_([a-z])/g, (_, c) => c.toUpperCase());
  if (camel in o) return o[camel];
  throw new Error(`no field ${name} in ${Object.keys(o)}`);
}

// the fields compared per topic (the rest is decoded too, and so checked to decode)
function pick(topic, o, logTime) {
  const t = Number(logTime);
  switch (topic) {
    case "/state":
      return [o.episode, o.step, o.index];
    case "/action":
      return [o.episode, o.step, o.index, o.mode];
    case "/reward":
      return [o.episode, o.step, o.reward, get(o, "next_state"), o.terminated, o.truncated, o.learned];
    case "/sensor/camera":
      return [o.episode, o.step, o.visible, get(o, "g_x"), get(o, "g_h")];
    case "/sensor/sonar":
      return [t, get(o, "frame_id"), o.ranges];
    case "/robot/pose":
      return [t, get(o, "parent_frame_id"), get(o, "child_frame_id"), o.translation.x, o.translation.y, o.rotation.z, o.rotation.w];
    case "/episode":
      return [o.index, o.world, o.seed, o.outcome, o.steps];
    case "/world":
      return [o.entities.length];
    default:
      return [];
  }
}

const files = process.argv.slice(2);
if (files.length === 0) {
  console.error("usage: node read_indexed.mjs REC.mcap ...");
  process.exit(2);
}
const handlers = await loadDecompressHandlers();
for (const path of files) {
  try {
    console.log(JSON.stringify(await readOne(path, handlers)));
  } catch (err) {
    console.error(`${path}: ${err.message}`);
    process.exit(1);
  }
}

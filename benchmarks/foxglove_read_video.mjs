// Foxglove's own MCAP reader (the TypeScript @mcap/core that Foxglove is built on) on a carpe session's video.
//
//   npm install --prefix DIR @mcap/core@2.2.2 fzstd@0.1.1
//   node benchmarks/foxglove_read_video.mjs SESSION.mcap DIR
//
// Reads the file through its summary (McapIndexedReader, zstd chunks through fzstd), finds the
// foxglove.CompressedVideo channel, decodes each message's protobuf with the schema the file carries (no carpe
// code), and checks what Foxglove's video panel needs: format "h264", Annex B data, SPS and PPS with every keyframe,
// the first message a keyframe. Prints one JSON line: {topic, schema, messages, keyframes, format, ...}; exit 1 when
// a check fails.

import { open } from "node:fs/promises";
import { createRequire } from "node:module";
import { join } from "node:path";

const [session, prefix] = process.argv.slice(2);
if (!session || !prefix) {
  console.error("usage: node foxglove_read_video.mjs SESSION.mcap NODE_PREFIX");
  process.exit(2);
}
// the packages live where `npm install --prefix` put them, not beside this script
const require = createRequire(join(prefix, "node_modules", "noop.js"));
const { McapIndexedReader } = require("@mcap/core");
const { decompress } = require("fzstd");

const file = await open(session, "r");
const readable = {
  size: async () => BigInt((await file.stat()).size),
  read: async (offset, length) => {
    const buffer = new Uint8Array(Number(length));
    await file.read(buffer, 0, Number(length), Number(offset));
    return buffer;
  },
};
const reader = await McapIndexedReader.Initialize({
  readable,
  decompressHandlers: { zstd: (data, size) => decompress(data, new Uint8Array(Number(size))) },
});

const channel = [...reader.channelsById.values()].find(
  (c) => reader.schemasById.get(c.schemaId)?.name === "foxglove.CompressedVideo",
);
if (!channel) {
  console.error(`${session}: no foxglove.CompressedVideo channel`);
  process.exit(1);
}

// foxglove.CompressedVideo: 1 timestamp (message), 2 frame_id (string), 3 data (bytes), 4 format (string)
function fields(bytes) {
  const out = {};
  let at = 0;
  const varint = () => {
    let value = 0n;
    let shift = 0n;
    for (;;) {
      const byte = bytes[at++];
      value |= BigInt(byte & 0x7f) << shift;
      if (byte < 0x80) return value;
      shift += 7n;
    }
  };
  while (at < bytes.length) {
    const key = Number(varint());
    const wire = key & 7;
    if (wire !== 2) throw new Error(`unexpected wire type ${wire}`);
    const length = Number(varint());
    out[key >> 3] = bytes.subarray(at, at + length);
    at += length;
  }
  return out;
}

function nalTypes(data) {
  const types = [];
  for (let i = 0; i + 3 < data.length; i++) {
    if (data[i] === 0 && data[i + 1] === 0 && data[i + 2] === 1) {
      const type = data[i + 3] & 0x1f;
      types.push(type);
      if (type >= 1 && type <= 5) break; // the slice: what follows is picture data
      i += 2;
    }
  }
  return types;
}

const text = new TextDecoder();
let messages = 0;
let keyframes = 0;
let firstIsKeyframe = null;
const formats = new Set();
const problems = [];
let lastSequence = -1;
for await (const message of reader.readMessages({ topics: [channel.topic] })) {
  const video = fields(message.data);
  formats.add(text.decode(video[4]));
  const data = video[3];
  const startCode = data[0] === 0 && data[1] === 0 && (data[2] === 1 || (data[2] === 0 && data[3] === 1));
  if (!startCode) problems.push(`message ${messages}: not Annex B`);
  const types = nalTypes(data);
  const idr = types.includes(5);
  if (idr) {
    keyframes++;
    if (!types.includes(7) || !types.includes(8)) problems.push(`frame ${message.sequence}: keyframe without SPS/PPS`);
  }
  if (firstIsKeyframe === null) firstIsKeyframe = idr;
  if (message.sequence <= lastSequence) problems.push(`frame ${message.sequence}: out of order`);
  lastSequence = message.sequence;
  messages++;
}
await file.close();
if (!firstIsKeyframe) problems.push("the first message is not a keyframe");
if (formats.size !== 1 || !formats.has("h264")) problems.push(`formats ${[...formats]}`);
const counted = reader.statistics?.channelMessageCounts.get(channel.id);
if (counted !== undefined && Number(counted) !== messages) problems.push(`statistics say ${counted} messages`);
console.log(
  JSON.stringify({
    topic: channel.topic,
    schema: reader.schemasById.get(channel.schemaId).name,
    messages,
    keyframes,
    formats: [...formats],
    first_is_keyframe: firstIsKeyframe,
    problems,
  }),
);
process.exit(problems.length ? 1 : 0);

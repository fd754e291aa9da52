// Reads every message of an MCAP file with @mcap/core and checks it, independently of our Python:
// each message parses with JSON.parse (strict JSON: no NaN, no Infinity), and each message of a
// channel whose schema is a `foxglove.*` one validates against that schema as published in the
// @foxglove/schemas npm package (with Ajv), so Foxglove's panels can read it.
// Takes one or more files; prints {file: {topic: {schemaName, count, badJson, foxglove, invalid,
// errors}}}.
import { open } from "node:fs/promises";
import * as foxgloveSchemas from "@foxglove/schemas/jsonschema.js";
import Ajv from "ajv";
import { indexedReader } from "./mcap_file.mjs";

// Foxglove's schemas use `contentEncoding` (base64), which Ajv's strict mode does not know.
const ajv = new Ajv({ allErrors: true, strict: false });
const validators = new Map();

function validatorFor(schemaName) {
  if (!schemaName || !schemaName.startsWith("foxglove.")) return null;
  if (!validators.has(schemaName)) {
    const schema = foxgloveSchemas[schemaName.slice("foxglove.".length)];
    validators.set(schemaName, schema ? ajv.compile(schema) : undefined);
  }
  return validators.get(schemaName);
}

async function check(path) {
  const handle = await open(path, "r");
  try {
    const reader = await indexedReader(handle);
    const channels = {};
    for (const [id, channel] of reader.channelsById) {
      const schema = reader.schemasById.get(channel.schemaId);
      const schemaName = schema ? schema.name : null;
      const validate = validatorFor(schemaName);
      channels[id] = {
        topic: channel.topic, schemaName, count: 0, badJson: 0,
        // null: not a foxglove schema; false: a foxglove.* name the package does not have
        foxglove: validate === null ? null : validate !== undefined, invalid: 0, errors: [],
        validate,
      };
    }
    const decoder = new TextDecoder("utf-8", { fatal: true });
    for await (const message of reader.readMessages()) {
      const entry = channels[message.channelId];
      entry.count += 1;
      let value;
      try {
        value = JSON.parse(decoder.decode(message.data));
      } catch {
        entry.badJson += 1;
        continue;
      }
      if (entry.validate && !entry.validate(value)) {
        entry.invalid += 1;
        if (entry.errors.length < 3) entry.errors.push(ajv.errorsText(entry.validate.errors));
      }
    }
    const byTopic = {};
    for (const { validate, topic, ...entry } of Object.values(channels)) byTopic[topic] = entry;
    return byTopic;
  } finally {
    await handle.close();
  }
}

const result = {};
for (const path of process.argv.slice(2)) result[path] = await check(path);
process.stdout.write(JSON.stringify(result));

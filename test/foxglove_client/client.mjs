// A Foxglove WebSocket client, as the Foxglove app is one: the protocol's own client library
// (@foxglove/ws-protocol), messages decoded with the schema each channel advertises (protobufjs,
// as the app decodes protobuf channels). Usage: node client.mjs URL PLAN_JSON
//   PLAN_JSON: {"topics": [...], "set": {name: value}, "refused": {name: value}, "out": DIR, "timeout_s": N}
// It subscribes to "topics", keeps the first message of each (images' bytes written to OUT/<i>.<format>),
// then reads every parameter, sets "set", tries "refused" and waits for the server's status message,
// and prints what it saw as one JSON object. Exit 0 when all of that happened, 1 on timeout.
import fs from "node:fs";
import path from "node:path";
import wsProtocol from "@foxglove/ws-protocol";
import protobuf from "protobufjs";
import descriptor from "protobufjs/ext/descriptor/index.js";
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;
const [url, planText] = process.argv.slice(2);
const plan = JSON.parse(planText);
const seen = { server: null, advertised: [], messages: {}, parameters: {}, set: null, refused: null, status: [] };
const decoders = new Map();
const client = new FoxgloveClient({ ws: new WebSocket(url, ["foxglove.sdk.v1"]) });

function finish(code) {
  console.log(JSON.stringify(seen));
  client.close();
  process.exit(code);
}
setTimeout(() => finish(1), (plan.timeout_s ?? 60) * 1000);

function decoder(channel) {
  if (channel.encoding === "json") {
    return (bytes) => JSON.parse(new TextDecoder().decode(bytes));
  }
  const root = protobuf.Root.fromDescriptor(descriptor.FileDescriptorSet.decode(Buffer.from(channel.schema, "base64")));
  const type = root.lookupType(channel.schemaName);
  return (bytes) => type.toObject(type.decode(bytes), { longs: Number, defaults: true });
}

client.on("serverInfo", (info) => { seen.server = info; });
client.on("status", (status) => { seen.status.push(status); if (seen.refused !== null) finish(0); });
client.on("advertise", (channels) => {
  for (const channel of channels) {
    seen.advertised.push({ topic: channel.topic, schema: channel.schemaName, encoding: channel.encoding });
    if (plan.topics.includes(channel.topic)) {
      decoders.set(client.subscribe(channel.id), { topic: channel.topic, decode: decoder(channel) });
    }
  }
});
client.on("message", ({ subscriptionId, data }) => {
  const { topic, decode } = decoders.get(subscriptionId);
  if (topic in seen.messages) return;
  const message = decode(new Uint8Array(data.buffer, data.byteOffset, data.byteLength));
  if (message.data instanceof Uint8Array) {
    const file = path.join(plan.out, `${Object.keys(seen.messages).length}.${message.format || "raw"}`);
    fs.writeFileSync(file, message.data);
    message.data = file;
  }
  seen.messages[topic] = message;
  if (plan.topics.every((wanted) => wanted in seen.messages)) client.getParameters([], "all");
});
client.on("parameterValues", ({ parameters, id }) => {
  if (id === "all") {
    for (const parameter of parameters) seen.parameters[parameter.name] = parameter.value;
    client.setParameters(Object.entries(plan.set).map(([name, value]) => ({ name, value })), "set");
  } else if (id === "set") {
    seen.set = parameters;
    client.setParameters(Object.entries(plan.refused).map(([name, value]) => ({ name, value })), "refused");
  } else if (id === "refused") {
    seen.refused = parameters;
    if (seen.status.length) finish(0);
  }
});
client.on("error", (error) => { seen.error = String(error); finish(1); });

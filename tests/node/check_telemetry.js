// An independent Foxglove WebSocket client (the npm package @foxglove/ws-protocol) that
// checks what wavecrab-telemetry serves. It subscribes to every channel it is offered and
// checks each message against the schema advertised with its channel: JSON messages with a
// JSON-schema validator (ajv), protobuf messages decoded and verified with protobufjs from
// the advertised descriptor set.
//
//   node check_telemetry.js URL SECONDS check   -> prints a JSON report; exit 0 if it holds
//   node check_telemetry.js URL SECONDS stall   -> subscribes to everything, never reads again
//   node check_telemetry.js URL SECONDS call NAME [JSON]  -> calls service NAME (or service
//                                                  id 1 when none is offered), prints the reply
"use strict";

const { FoxgloveClient } = require("@foxglove/ws-protocol");
const WebSocket = require("ws");
const Ajv2020 = require("ajv/dist/2020").default;
const protobuf = require("protobufjs");
const descriptor = require("protobufjs/ext/descriptor");

const [url, secondsArg, mode, serviceName, serviceJson] = process.argv.slice(2);
const seconds = Number(secondsArg);
const ws = new WebSocket(url, ["foxglove.sdk.v1"]);

if (mode === "stall") {
  // Subscribe to everything, then stop reading: the socket's receive buffer fills and the
  // server's queue for this client with it.
  ws.on("message", (data) => {
    const text = data.toString();
    if (!text.startsWith("{")) return;
    const msg = JSON.parse(text);
    if (msg.op === "advertise") {
      const subscriptions = msg.channels.map((c, i) => ({ id: 1000 + i, channelId: c.id }));
      ws.send(JSON.stringify({ op: "subscribe", subscriptions }));
      ws.pause();
      ws._socket.pause();
    }
  });
  setTimeout(() => process.exit(0), seconds * 1000);
  return;
}

const client = new FoxgloveClient({ ws });
const ajv = new Ajv2020({ strict: false, allErrors: false, validateFormats: false });
const channels = new Map(); // subscription id -> { channel, check }
const counts = {};
const invalid = [];
const setpointsByTick = new Map();
const sceneByTick = new Map();
const services = [];
let firstAt = null;
let replies = [];
let failures = [];
let statuses = [];

function checker(channel) {
  if (channel.encoding === "json" && channel.schemaEncoding === "jsonschema") {
    const validate = ajv.compile(JSON.parse(channel.schema));
    return (bytes) => {
      const v = JSON.parse(Buffer.from(bytes).toString("utf8"));
      return validate(v) ? [null, v] : [ajv.errorsText(validate.errors), v];
    };
  }
  if (channel.encoding === "protobuf") {
    const set = descriptor.FileDescriptorSet.decode(Buffer.from(channel.schema, "base64"));
    const root = protobuf.Root.fromDescriptor(set);
    const type = root.lookupType(channel.schemaName);
    return (bytes) => {
      let m;
      try {
        m = type.decode(bytes);
      } catch (e) {
        return [String(e), null];
      }
      const err = type.verify(m);
      return [err, type.toObject(m, { longs: Number, defaults: true })];
    };
  }
  return () => [`unknown encoding ${channel.encoding}/${channel.schemaEncoding}`, null];
}

client.on("advertise", (list) => {
  for (const channel of list) {
    let check;
    try {
      check = checker(channel);
    } catch (e) {
      invalid.push({ topic: channel.topic, error: `schema: ${e}` });
      continue;
    }
    const id = client.subscribe(channel.id);
    channels.set(id, { channel, check });
    counts[channel.topic] = 0;
  }
});

client.on("advertiseServices", (list) => services.push(...list));
client.on("serviceCallResponse", (r) => replies.push(Buffer.from(r.data.buffer, r.data.byteOffset, r.data.byteLength).toString("utf8")));
client.on("serviceCallFailure", (f) => failures.push(f.message));
client.on("status", (s) => statuses.push(s.message));

client.on("message", ({ subscriptionId, data }) => {
  const sub = channels.get(subscriptionId);
  if (!sub) return;
  const bytes = new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
  const topic = sub.channel.topic;
  if (firstAt === null) firstAt = Date.now();
  counts[topic] += 1;
  const [err, v] = sub.check(bytes);
  if (err) {
    if (invalid.length < 20) invalid.push({ topic, error: err });
    return;
  }
  if (topic === "/setpoints") {
    setpointsByTick.set(v.tick, v.foot_mm.slice(0, v.legs));
  } else if (topic === "/scene") {
    const feet = v.entities.find((e) => e.id === "feet_commanded");
    if (feet) {
      const tick = Number(feet.metadata.find((kv) => kv.key === "tick").value);
      sceneByTick.set(tick, feet.spheres.map((s) => s.pose.position));
    }
  }
});

client.on("error", (e) => {
  console.error(`client error: ${e && e.message ? e.message : e}`);
});

function report() {
  const elapsed = (Date.now() - (firstAt ?? Date.now())) / 1000;
  const rates = {};
  for (const [t, n] of Object.entries(counts)) rates[t] = elapsed > 0 ? n / elapsed : 0;
  let compared = 0;
  const mismatches = [];
  for (const [tick, feet] of sceneByTick) {
    const sp = setpointsByTick.get(tick);
    if (!sp) continue;
    compared += 1;
    feet.forEach((p, i) => {
      const d = Math.max(
        Math.abs(p.x - sp[i].x / 1000),
        Math.abs(p.y - sp[i].y / 1000),
        Math.abs(p.z - sp[i].z / 1000),
      );
      if (!(d < 1e-9) && mismatches.length < 10) mismatches.push({ tick, leg: i + 1, scene: p, setpoint: sp[i] });
    });
  }
  return { elapsed_s: elapsed, counts, rates, invalid, scene_ticks_compared: compared, mismatches, services: services.map((s) => s.name) };
}

if (mode === "call") {
  setTimeout(() => {
    const svc = services.find((s) => s.name === serviceName);
    const payload = Buffer.from(serviceJson ?? "{}", "utf8");
    client.sendServiceCallRequest({ serviceId: svc ? svc.id : 1, callId: 1, encoding: "json", data: payload });
    setTimeout(() => {
      console.log(JSON.stringify({ offered: services.map((s) => s.name), replies, failures, statuses }));
      client.close();
      process.exit(svc && replies.length > 0 ? 0 : 1);
    }, 4000);
  }, 1000);
} else {
  setTimeout(() => {
    const r = report();
    console.log(JSON.stringify(r));
    client.close();
    const ok = r.invalid.length === 0 && r.mismatches.length === 0 && Object.keys(r.counts).length > 0;
    process.exit(ok ? 0 : 1);
  }, seconds * 1000);
}

// An independent Foxglove WebSocket client for tests/test_live_view.py.
//
//   node live_view_client.js ws://127.0.0.1:PORT [--stall-after N]
//
// Connects with Foxglove's own client (@foxglove/ws-protocol), subscribes to every
// channel the server advertises, decodes protobuf messages with protobufjs from the
// advertised schema (a base64 FileDescriptorSet, as the Foxglove app does), and prints one
// JSON object per line on stdout: {"event": "open" | "advertise" | "subscribed" |
// "message" | "unadvertise" | "stalled" | "close" | "error", ...}. Bytes fields come out
// base64, 64-bit integers as strings, field names as in the .proto (protobufjs keeps
// the names of a descriptor). With --stall-after N it stops reading the socket
// once N channels are subscribed (a viewer that has frozen). Exits when stdin closes.
"use strict";

const { FoxgloveClient } = require("@foxglove/ws-protocol");
const protobufjs = require("protobufjs");
const { FileDescriptorSet } = require("protobufjs/ext/descriptor");
const WebSocket = require("ws");

function emit(obj) {
  process.stdout.write(JSON.stringify(obj) + "\n");
}

function main(argv) {
  const url = argv[0];
  const stallAt = argv[1] === "--stall-after" ? Number(argv[2]) : Infinity;
  // The Foxglove SDK's server (foxglove-sdk 0.30) accepts only the subprotocol
  // "foxglove.sdk.v1", the same protocol as ws-protocol's "foxglove.websocket.v1" under a
  // new name (foxglove discussions #1131; ws-protocol >= 0.7.5 leaves the choice to the
  // socket, ws-protocol PR #916).
  const ws = new WebSocket(url, ["foxglove.sdk.v1", FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
  const client = new FoxgloveClient({ ws });
  const subscriptions = new Map(); // subscription id -> {topic, schemaName, decode}
  let subscribed = 0;

  client.on("open", () => emit({ event: "open" }));
  client.on("error", (error) => emit({ event: "error", message: String(error) }));
  client.on("close", () => emit({ event: "close" }));
  client.on("advertise", (channels) => {
    for (const channel of channels) {
      emit({
        event: "advertise",
        id: channel.id,
        topic: channel.topic,
        encoding: channel.encoding,
        schemaName: channel.schemaName,
        schemaEncoding: channel.schemaEncoding,
      });
      if (channel.encoding !== "protobuf") {
        emit({ event: "error", message: `unexpected encoding ${channel.encoding}` });
        continue;
      }
      const root = protobufjs.Root.fromDescriptor(
        FileDescriptorSet.decode(Buffer.from(channel.schema, "base64")),
      );
      const type = root.lookupType(channel.schemaName);
      const decode = (data) =>
        type.toObject(type.decode(new Uint8Array(data.buffer, data.byteOffset, data.byteLength)), {
          longs: String,
          enums: String,
          bytes: String,
          defaults: true, // zero values too (proto3 leaves them off the wire)
        });
      const id = client.subscribe(channel.id);
      subscriptions.set(id, { topic: channel.topic, schemaName: channel.schemaName, decode });
      emit({ event: "subscribed", topic: channel.topic });
      subscribed += 1;
      if (subscribed >= stallAt) {
        ws._socket.pause(); // stop reading: the server's sends back up
        emit({ event: "stalled" });
      }
    }
  });
  client.on("unadvertise", (ids) => emit({ event: "unadvertise", ids }));
  client.on("message", ({ subscriptionId, timestamp, data }) => {
    const sub = subscriptions.get(subscriptionId);
    emit({
      event: "message",
      topic: sub.topic,
      schemaName: sub.schemaName,
      timestamp: String(timestamp),
      data: sub.decode(data),
    });
  });
  process.stdin.on("end", () => {
    // A closing handshake; node then exits by itself once stdout is written out (an
    // explicit process.exit could cut a pending line short on a pipe).
    client.close();
    if (stallAt !== Infinity) ws._socket.resume();
    setTimeout(() => ws.terminate(), 2000).unref();
  });
  process.stdin.resume();
}

main(process.argv.slice(2));

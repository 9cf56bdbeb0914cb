// A real client of the Foxglove WebSocket protocol (@foxglove/ws-protocol over `ws`), for
// tests/test_foxglove.py: prints one JSON line per event on stdout.
//   node client.mjs ws://127.0.0.1:PORT TOPIC COUNT TIMEOUT_MS
// {"event":"serverInfo",...}, {"event":"advertise","channels":[...]} (each advertisement),
// {"event":"message","topic":...,"data":<the JSON message>} for COUNT messages of TOPIC,
// then it closes. Exit status 2 on a timeout or an error.
import wsProtocol from "@foxglove/ws-protocol"; // CommonJS: its exports are the default
import WebSocket from "ws";

const { FoxgloveClient } = wsProtocol;

const [url, topic, countText, timeoutText] = process.argv.slice(2);
const wanted = Number(countText ?? "5");
const out = (event) => process.stdout.write(JSON.stringify(event) + "\n");
const fail = (why) => {
  out({ event: "error", why: String(why) });
  process.exit(2);
};
setTimeout(() => fail("timeout"), Number(timeoutText ?? "15000"));

// The foxglove-sdk server speaks "foxglove.sdk.v1" (the same protocol as
// "foxglove.websocket.v1", renamed); the client takes the socket it is given.
const ws = new WebSocket(url, ["foxglove.sdk.v1", FoxgloveClient.SUPPORTED_SUBPROTOCOL]);
const client = new FoxgloveClient({ ws });
const channels = new Map();
const subscriptions = new Map(); // subscription id -> topic
let subscribed = null;
let received = 0;
const decoder = new TextDecoder();

client.on("error", (error) => fail(error));
client.on("serverInfo", (info) => out({ event: "serverInfo", name: info.name }));
client.on("advertise", (advertised) => {
  for (const channel of advertised) channels.set(channel.id, channel);
  out({ event: "advertise", channels: advertised });
  const match = advertised.find((channel) => channel.topic === topic);
  if (match && subscribed === null) {
    subscribed = client.subscribe(match.id);
    subscriptions.set(subscribed, match.topic);
    out({ event: "subscribed", topic, channelId: match.id });
  }
});
client.on("message", ({ subscriptionId, timestamp, data }) => {
  const bytes = new Uint8Array(data.buffer, data.byteOffset, data.byteLength);
  const body = JSON.parse(decoder.decode(bytes));
  const topicOf = subscriptions.get(subscriptionId);
  out({ event: "message", topic: topicOf, timestamp: String(timestamp), data: body });
  received += 1;
  if (received >= wanted) {
    client.close();
    process.exit(0);
  }
});

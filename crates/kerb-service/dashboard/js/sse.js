// A job's event stream (GET /v1/jobs/{id}/events), read with fetch() rather than EventSource:
// EventSource cannot send an Authorization header, and the API keeps its token on /v1 with no
// exception for streams (a token in the URL would end up in logs and history). fetch() sends
// the header; reconnecting is done here as EventSource would, resuming after the last event id
// (`?since=`), so nothing is lost and nothing arrives twice.

import { request } from "./api.js";

const FINAL = new Set(["succeeded", "failed", "cancelled"]);

/** Splits a text/event-stream body into {id, event, data} messages. */
async function* messages(body) {
  const reader = body.pipeThrough(new TextDecoderStream()).getReader();
  let buffer = "";
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return;
    buffer += value.replaceAll("\r", "");
    let end;
    while ((end = buffer.indexOf("\n\n")) >= 0) {
      const block = buffer.slice(0, end);
      buffer = buffer.slice(end + 2);
      const message = parseBlock(block);
      if (message.data !== undefined) yield message;
    }
  }
}

function parseBlock(block) {
  const message = {};
  for (const line of block.split("\n")) {
    if (line.startsWith(":")) continue; // keep-alive comment
    const colon = line.indexOf(":");
    const field = colon < 0 ? line : line.slice(0, colon);
    const value = colon < 0 ? "" : line.slice(colon + 1).replace(/^ /, "");
    if (field === "data") message.data = message.data === undefined ? value : `${message.data}\n${value}`;
    else if (field === "id" || field === "event") message[field] = value;
  }
  return message;
}

const sleep = (ms, signal) => new Promise((resolve) => {
  const timer = setTimeout(resolve, ms);
  signal.addEventListener("abort", () => { clearTimeout(timer); resolve(); }, { once: true });
});

/**
 * Calls `onEvent` with every event of job `id` (history first, then live) until the job
 * reaches a final status or `signal` aborts; reconnects with backoff when the stream breaks.
 */
export async function followJob(id, onEvent, signal) {
  let last = null;
  let delay = 500;
  while (!signal.aborted) {
    try {
      const since = last ? `?since=${encodeURIComponent(last)}` : "";
      const response = await request(`/v1/jobs/${encodeURIComponent(id)}/events${since}`, {
        signal, headers: { accept: "text/event-stream" },
      });
      if (!response.ok) return; // a deleted job (404): nothing more will come
      for await (const message of messages(response.body)) {
        if (message.id) last = message.id;
        const event = JSON.parse(message.data);
        onEvent(event);
        delay = 500;
        if (event.type === "status" && FINAL.has(event.status)) return;
      }
    } catch (error) {
      if (signal.aborted) return;
    }
    await sleep(delay, signal);
    delay = Math.min(delay * 2, 10_000);
  }
}

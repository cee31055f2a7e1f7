// Module worker: streams a model (a URL or a File), parses it as the bytes arrive and posts
// the packed rows to the page (formats.js). The page never parses: it stays responsive for
// files of hundreds of MB, and memory holds only the bytes not yet parsed.
import {FormatError, parserFor} from "./formats.js";

async function* chunks(source) {
  if (source.file) {
    postMessage({type: "size", total: source.file.size});
    const reader = source.file.stream().getReader();
    for (;;) { const {done, value} = await reader.read(); if (done) return; yield value; }
  }
  const resp = await fetch(source.url);
  if (!resp.ok) throw new FormatError(`HTTP ${resp.status} ${resp.statusText} for ${source.url}`);
  const total = Number(resp.headers.get("Content-Length")) || null;
  postMessage({type: "size", total});
  const reader = resp.body.getReader();
  for (;;) { const {done, value} = await reader.read(); if (done) return; yield value; }
}

async function load(source) {
  let parser = null;
  let loaded = 0;
  const pending = [];
  const emit = (ev) => {
    const transfer = [];
    if (ev.type === "rows") transfer.push(ev.a.buffer, ev.b.buffer);
    postMessage(ev, [...new Set(transfer)]);
  };
  try {
    for await (const piece of chunks(source)) {
      loaded += piece.length;
      if (!parser) {
        pending.push(piece);
        const have = pending.reduce((n, p) => n + p.length, 0);
        if (have < 8) continue;
        const first = new Uint8Array(have);
        let o = 0;
        for (const p of pending) { first.set(p, o); o += p.length; }
        parser = parserFor(first, emit);
        parser.push(first);
      } else {
        parser.push(piece);
      }
      postMessage({type: "progress", loaded});
    }
    if (!parser) throw new FormatError(loaded ? `only ${loaded} bytes: not a model file` : "the file is empty");
    parser.finish();
  } catch (e) {
    const msg = e instanceof FormatError ? e.message : `${e.name || "Error"}: ${e.message}`;
    postMessage({type: "error", message: msg});
  }
}

onmessage = (ev) => load(ev.data);  // the page terminates the worker to cancel a load

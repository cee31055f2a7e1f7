// node tests/js/parse_model.mjs FILE -> JSON on stdout: the events of the viewer's parser
// (dpges/web/static/formats.js) for FILE, fed in small pieces as a network would deliver them.
import {readFileSync} from "node:fs";
import {parserFor, FormatError} from "../../dpges/web/static/formats.js";

const bytes = new Uint8Array(readFileSync(process.argv[2]));
const piece = Number(process.argv[3] || 4099);
const out = {header: null, rows: {surfels: [], gaussians: []}, done: null, error: null};
const emit = (ev) => {
  if (ev.type === "header") out.header = ev;
  else if (ev.type === "rows") {
    const half = ev.half;
    out.rows[ev.set].push({start: ev.start, count: ev.count, half, a: Array.from(ev.a), b: Array.from(ev.b)});
  } else if (ev.type === "done") out.done = ev;
};
try {
  const parser = parserFor(bytes.subarray(0, 8), emit);
  for (let i = 0; i < bytes.length; i += piece) parser.push(bytes.slice(i, i + piece));
  parser.finish();
} catch (e) {
  out.error = (e instanceof FormatError ? "FormatError: " : "Error: ") + e.message;
}
process.stdout.write(JSON.stringify(out));

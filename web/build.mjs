// Bundles the dashboard into dist/ (app.js, app.css, index.html), deterministically:
// no timestamps, no source maps with absolute paths, fixed file names. postfitd embeds
// dist/ with include_bytes!, and CI checks that a rebuild leaves dist/ unchanged.
import { build } from "esbuild";
import { copyFileSync, existsSync, mkdirSync, readdirSync, readFileSync, writeFileSync } from "node:fs";
import { gzipSync } from "node:zlib";

const LIMIT_GZIP_BYTES = 250 * 1024;

mkdirSync("dist", { recursive: true });
const result = await build({
  entryPoints: { app: "src/main.ts" },
  metafile: true,
  outdir: "dist",
  bundle: true,
  minify: true,
  format: "iife",
  target: ["es2022"],
  platform: "browser",
  legalComments: "eof",
  charset: "utf8",
  logLevel: "warning",
});
copyFileSync("src/index.html", "dist/index.html");
writeFileSync("dist/licenses.txt", licenses(Object.keys(result.metafile.inputs)));

/**
 * The third-party licences of what the bundle holds (esbuild's metafile names every
 * input): for each package, its name, version and SPDX licence, then its own licence
 * file where it ships one, else the distinct licence headers of the files bundled
 * from it; and the Apache License 2.0's text once (web/licenses/), which the Apache
 * packages' headers refer to but do not ship.
 */
function licenses(inputs) {
  const files = new Map();
  for (const input of inputs) {
    const m = /^node_modules\/((?:@[^/]+\/)?[^/]+)\//.exec(input);
    if (!m) continue;
    if (!files.has(m[1])) files.set(m[1], []);
    files.get(m[1]).push(input);
  }
  const parts = ["Third-party software in this page (the postfit dashboard's bundle), with its licences.\n"];
  let apache = false;
  for (const name of [...files.keys()].sort()) {
    const dir = `node_modules/${name}`;
    const pkg = JSON.parse(readFileSync(`${dir}/package.json`, "utf8"));
    apache ||= /Apache-2\.0/.test(pkg.license ?? "");
    parts.push(`${"=".repeat(78)}\n${pkg.name} ${pkg.version} (${pkg.license})\n${"=".repeat(78)}\n`);
    const own = readdirSync(dir).filter((f) => /^(licen[cs]e|copying|notice)/i.test(f)).sort();
    if (own.length) {
      for (const f of own) parts.push(readFileSync(`${dir}/${f}`, "utf8").trim() + "\n");
      continue;
    }
    const headers = new Set();
    for (const f of files.get(name).sort()) {
      // The leading run of line comments, or a leading block comment: the file's header.
      const text = readFileSync(f, "utf8").trimStart();
      const header = (/^(\/\/[^\n]*\n)+/.exec(text) ?? /^\/\*[\s\S]*?\*\//.exec(text))?.[0] ?? "";
      // An Apache header ends at its last sentence; a comment on the code may follow.
      const end = header.indexOf("limitations under the License.");
      const licence = end < 0 ? header : header.slice(0, end + "limitations under the License.".length);
      if (/copyright/i.test(licence)) headers.add(licence.trim());
    }
    if (!headers.size) throw new Error(`${name}: no licence file and no licence header in what is bundled`);
    parts.push([...headers].join("\n\n") + "\n");
  }
  if (apache) parts.push(`${"=".repeat(78)}\nApache License 2.0 (the text the headers above refer to)\n${"=".repeat(78)}\n${readFileSync("licenses/Apache-2.0.txt", "utf8").trim()}\n`);
  return parts.join("\n");
}

let total = 0;
for (const name of ["app.js", "app.css", "index.html"]) {
  const bytes = readFileSync(`dist/${name}`);
  const gz = gzipSync(bytes, { level: 9 }).length;
  total += gz;
  console.log(`dist/${name}: ${bytes.length} B, ${gz} B gzipped`);
}
console.log(`total: ${total} B gzipped (limit ${LIMIT_GZIP_BYTES})`);
if (total > LIMIT_GZIP_BYTES) {
  console.error("the bundle is over its size budget");
  process.exit(1);
}

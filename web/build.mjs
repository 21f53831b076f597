// Bundles the dashboard into dist/ (app.js, app.css, index.html), deterministically:
// no timestamps, no source maps with absolute paths, fixed file names. postfitd embeds
// dist/ with include_bytes!, and CI checks that a rebuild leaves dist/ unchanged.
import { build } from "esbuild";
import { copyFileSync, mkdirSync, readFileSync } from "node:fs";
import { gzipSync } from "node:zlib";

const LIMIT_GZIP_BYTES = 250 * 1024;

mkdirSync("dist", { recursive: true });
await build({
  entryPoints: { app: "src/main.ts" },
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

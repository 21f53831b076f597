// Browser tests of the lab dashboard: Debian's chromium driven by playwright-core,
// against a postfitd that the caller started (tests/it/dashboard.rs runs this with the
// daemon on 127.0.0.1 and the virtual clock).
//
//   node tests/dashboard.mjs <host:port> <scenario> [options as JSON]
//
// Every wait is on a page condition with a bounded timeout; nothing sleeps. The script
// prints `STEP <name>` lines as it goes (the Rust side may act on them) and one
// `RESULT <json>` line at the end; it exits 0 when every assertion held.
import { mkdtempSync, rmSync, mkdirSync } from "node:fs";
import { tmpdir } from "node:os";
import { join, dirname } from "node:path";
import { createInterface } from "node:readline";
import { chromium } from "playwright-core";

const [addr, scenario, optionsJson] = process.argv.slice(2);
if (!addr || !scenario) {
  console.error("usage: node tests/dashboard.mjs <host:port> <scenario> [options-json]");
  process.exit(2);
}
const options = optionsJson ? JSON.parse(optionsJson) : {};
const base = `http://${addr}/`;
const WAIT_MS = options.wait_ms ?? 30_000;
const executablePath = process.env.POSTFIT_CHROMIUM ?? "/usr/bin/chromium";

function step(name, detail) {
  console.log(`STEP ${name}${detail === undefined ? "" : " " + JSON.stringify(detail)}`);
}

function check(ok, message) {
  if (!ok) throw new Error(`assertion failed: ${message}`);
}

/** Lines from the caller on stdin (the Rust side answers STEP lines with GO lines). */
const stdin = createInterface({ input: process.stdin });
const stdinLines = [];
let stdinWaiter = null;
stdin.on("line", (line) => {
  stdinLines.push(line);
  stdinWaiter?.();
});
async function waitForStdin(expected) {
  const deadline = Date.now() + WAIT_MS;
  for (;;) {
    const i = stdinLines.indexOf(expected);
    if (i >= 0) {
      stdinLines.splice(i, 1);
      return;
    }
    if (Date.now() > deadline) throw new Error(`no ${expected} on stdin within ${WAIT_MS} ms`);
    await new Promise((resolve) => {
      stdinWaiter = resolve;
      setTimeout(resolve, 250).unref();
    });
  }
}

/** Viridis as the page (and postfitctl) draws it, for reading heights back. */
const VIRIDIS = [
  [68, 1, 84], [70, 50, 127], [54, 92, 141], [39, 127, 143],
  [31, 162, 136], [74, 194, 110], [160, 219, 57], [254, 232, 37],
];
const LUT = Array.from({ length: 256 }, (_, i) => {
  const x = (i / 255) * 7;
  const k = Math.min(6, Math.floor(x));
  const f = x - k;
  return VIRIDIS[k].map((c, j) => Math.round(c + (VIRIDIS[k + 1][j] - c) * f));
});

/** The colour-map position (0..1) of each pixel of an RGBA image, nearest entry. */
function invert(rgba) {
  const out = [];
  for (let p = 0; p < rgba.length; p += 4) {
    if (rgba[p + 3] === 0) {
      out.push(null);
      continue;
    }
    let best = 0;
    let bestD = Infinity;
    for (let i = 0; i < 256; i++) {
      const [r, g, b] = LUT[i];
      const d = (r - rgba[p]) ** 2 + (g - rgba[p + 1]) ** 2 + (b - rgba[p + 2]) ** 2;
      if (d < bestD) ((bestD = d), (best = i));
    }
    out.push(best / 255);
  }
  return out;
}

const userDataDirs = [];
/** A fresh browser (its own profile, so its own connection pool). */
async function launch() {
  const userDataDir = mkdtempSync(join(tmpdir(), "postfit-chromium-"));
  userDataDirs.push(userDataDir);
  const ctx = await chromium.launchPersistentContext(userDataDir, {
    executablePath,
    headless: true,
    args: [
      "--no-sandbox",
      "--headless",
      "--disable-gpu",
      "--disable-quic",
      "--no-first-run",
      "--disable-background-networking",
      "--disable-component-update",
      "--disable-sync",
    ],
    viewport: { width: 1400, height: 1000 },
  });
  ctx.setDefaultTimeout(WAIT_MS);
  contexts.push(ctx);
  return ctx;
}
const contexts = [];
const context = await launch();

const consoleErrors = [];
// Set while a scenario has the daemon away on purpose: a request refused then is
// what the page is expected to meet, counted apart, not a page error.
let daemonAway = false;
const refusedWhileAway = [];
const pages = [];
async function open(ctx = context) {
  const page = await ctx.newPage();
  pages.push(page);
  page.on("console", (m) => {
    if (m.type() !== "error") return;
    if (daemonAway && m.text().includes("net::ERR_CONNECTION_REFUSED")) refusedWhileAway.push(m.text());
    else consoleErrors.push(m.text());
  });
  page.on("pageerror", (e) => consoleErrors.push(String(e)));
  page.on("response", (r) => {
    if (r.status() >= 400 && !options.expect_http_errors) consoleErrors.push(`HTTP ${r.status()} ${r.url()}`);
  });
  await page.goto(base);
  return page;
}

const byId = (id) => `[data-testid="${id}"]`;

/** Waits for `fn(arg)` to hold in `page`, polled every 50 ms (not on animation frames:
 * a page in a background tab gets none). */
function until(page, fn, arg) {
  return page.waitForFunction(fn, arg, { polling: 50, timeout: WAIT_MS });
}

async function waitConnected(page) {
  await page.waitForSelector(`${byId("connection")}[data-state="connected"]`);
  await page.waitForSelector("body[data-ready=true]");
}

async function waitIdle(page) {
  await until(page, () => document.querySelector('[data-testid="state"]')?.dataset.state === "idle");
}

/** Waits until the shown frame has all its lines; returns its id. */
async function waitFrameComplete(page, notId = "") {
  await until(page, (notId) => {
    const f = window.postfitDashboard.frame();
    return f && f.id !== notId && f.count === f.lines;
  }, notId);
  return page.evaluate(() => window.postfitDashboard.frame().id);
}

async function canvasPositions(page) {
  return page.evaluate(() => {
    const c = document.querySelector('[data-testid="frame-trace"]');
    const data = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
    return { width: c.width, height: c.height, rgba: Array.from(data) };
  });
}

async function heapBytes(page) {
  const cdp = await context.newCDPSession(page);
  await cdp.send("HeapProfiler.collectGarbage");
  const { usedSize } = await cdp.send("Runtime.getHeapUsage");
  await cdp.detach();
  return usedSize;
}

/** Self size by constructor name in a heap snapshot (to find what grows). */
async function heapByName(page) {
  const cdp = await context.newCDPSession(page);
  await cdp.send("HeapProfiler.collectGarbage");
  let chunks = "";
  cdp.on("HeapProfiler.addHeapSnapshotChunk", (e) => (chunks += e.chunk));
  await cdp.send("HeapProfiler.takeHeapSnapshot", { reportProgress: false });
  await cdp.detach();
  const snap = JSON.parse(chunks);
  const f = snap.snapshot.meta.node_fields;
  const types = snap.snapshot.meta.node_types[0];
  const n = f.length;
  const by = new Map();
  for (let i = 0; i < snap.nodes.length; i += n) {
    const key = `${types[snap.nodes[i]]}:${snap.strings[snap.nodes[i + 1]].slice(0, 60)}`;
    const e = by.get(key) ?? [0, 0];
    e[0] += snap.nodes[i + 3];
    e[1] += 1;
    by.set(key, e);
  }
  return by;
}

const scenarios = {
  /** The page loads, shows the state; Start frame runs to the end; the trace canvas. */
  async frame() {
    const page = await open();
    await waitConnected(page);
    const state = await page.textContent(byId("state"));
    check(state === "idle", `state shown is ${state}`);
    const firstStatusMs = await page.evaluate(() => performance.getEntriesByName("postfit:first-status-painted")[0]?.startTime ?? null);
    step("loaded", { state, first_status_ms: firstStatusMs });
    const before = await page.evaluate(() => window.postfitDashboard.frame()?.id ?? "");
    await page.click(byId("start-frame"));
    const frameId = await waitFrameComplete(page, before);
    await waitIdle(page);
    await until(page, (id) => document.querySelector('[data-testid="frame-id"]').textContent === id, frameId);
    await page.waitForSelector(`${byId("frames-list")} li[data-frame-id="${frameId}"]`);
    // Its thumbnail is the daemon's preview, drawn at the preview's size (the frame's
    // own, below 128 pixels a side), and its label tells it apart.
    await until(page, (id) => document.querySelector(`li[data-frame-id="${id}"] canvas`)?.width > 0, frameId);
    const thumb = await page.evaluate((id) => {
      const c = document.querySelector(`li[data-frame-id="${id}"] canvas`);
      return { width: c.width, height: c.height, title: c.title, label: document.querySelector(`li[data-frame-id="${id}"] .thumb-label`).textContent };
    }, frameId);
    const linesText = await page.textContent(byId("frame-lines"));
    const { width, height, rgba } = await canvasPositions(page);
    if (options.screenshot) {
      mkdirSync(dirname(options.screenshot), { recursive: true });
      await page.screenshot({ path: options.screenshot, fullPage: true });
    }
    const barTicks = await page.evaluate(() => [...document.querySelectorAll('[data-testid="bar-ticks"] .tick')].map((t) => [Number(t.dataset.value), t.style.bottom]));
    return { state, first_status_ms: firstStatusMs, frame_id: frameId, lines_text: linesText, width, height, positions: invert(rgba), thumb, bar_ticks: barTicks };
  },

  /** The fit panel shows the refinement of each frame's fit: the first frame's, then
   * the next one's, which starts from the correction carried from the first. */
  async refinement() {
    const page = await open();
    await waitConnected(page);
    const frames = [];
    let last = await page.evaluate(() => window.postfitDashboard.frame()?.id ?? "");
    for (let i = 0; i < 2; i++) {
      await page.click(byId("start-frame"));
      last = await waitFrameComplete(page, last);
      await waitIdle(page);
      const shown = await page.evaluate(() => {
        const el = document.querySelector('[data-testid="fit-refinement"]');
        const passes = document.querySelector('[data-testid="fit-passes"]');
        return {
          text: el.textContent,
          iterations: Number(el.dataset.iterations),
          carried: el.dataset.carried === "true",
          plotted: (passes.dataset.errors ?? "").split(" ").filter((e) => e !== "").map(Number),
          plot_drawn: !!passes.querySelector("canvas"),
        };
      });
      check(shown.iterations > 0, `frame ${last}: the fit panel shows no refinement (${shown.text})`);
      frames.push({ frame_id: last, ...shown });
      step("refinement shown", frames[i]);
    }
    return { frames };
  },

  /** Control across pages: a page acquires the lease, both pages show who holds it
   * (the other with its controls disabled), the holding page starts a frame with it,
   * then releases it and both show control free again. */
  async lease() {
    const holderText = () => document.querySelector('[data-testid="lease-holder"]').textContent;
    const holderIs = (page, test, value) =>
      until(page, ([test, value]) => {
        const text = document.querySelector('[data-testid="lease-holder"]').textContent;
        return test === "ends" ? text.endsWith(value) : test === "is" ? text === value : text !== value;
      }, [test, value]);
    const one = await open();
    await waitConnected(one);
    const two = await open(await launch());
    await waitConnected(two);
    const clicked = Date.now();
    await one.click(byId("acquire-control"));
    await holderIs(one, "ends", "(this tab)");
    const holderOne = await one.evaluate(holderText);
    await holderIs(two, "not", "free");
    // A figure for BENCHMARKS (polled every 50 ms), not a check.
    const seenByTwoMs = Date.now() - clicked;
    const holderTwo = await two.evaluate(holderText);
    check(holderOne === `${holderTwo} (this tab)`, `the pages show one holder: ${holderOne} / ${holderTwo}`);
    const gates = (page) =>
      page.evaluate(() =>
        Object.fromEntries(["start-frame", "renew-control", "release-control"].map((id) => [id, document.querySelector(`[data-testid="${id}"]`).disabled])),
      );
    const [gatesOne, gatesTwo] = [await gates(one), await gates(two)];
    check(!gatesOne["start-frame"] && !gatesOne["renew-control"] && !gatesOne["release-control"], `the holding page may start, renew and release: ${JSON.stringify(gatesOne)}`);
    check(gatesTwo["start-frame"], "the other page may not start a frame");
    step("lease shown", { holder_one: holderOne, holder_two: holderTwo });
    const before = await one.evaluate(() => window.postfitDashboard.frame()?.id ?? "");
    await one.click(byId("start-frame"));
    const frameId = await waitFrameComplete(one, before);
    await waitIdle(one);
    const message = await one.textContent(byId("message"));
    check(!/refused/.test(message), `the holding page's frame was not refused: ${message}`);
    await one.click(byId("release-control"));
    for (const page of [one, two]) await holderIs(page, "is", "free");
    // The other page takes control (the first shows until when), then is closed: its
    // lease is given back, not left to lapse.
    await two.click(byId("acquire-control"));
    await holderIs(two, "ends", "(this tab)");
    await holderIs(one, "not", "free");
    const expiryOnOne = await one.textContent("#lease-expiry");
    check(/^expires /.test(expiryOnOne), `the other page shows when the lease expires: "${expiryOnOne}"`);
    const lapsesAtMs = await two.evaluate(() => JSON.parse(sessionStorage.getItem("postfit.lease")).expiresMs);
    await two.close({ runBeforeUnload: true });
    await holderIs(one, "is", "free");
    const freedBeforeLapseMs = lapsesAtMs - Date.now();
    check(freedBeforeLapseMs > 0, `the closed page's lease lapsed instead of being given back`);
    return {
      holder_one: holderOne,
      holder_two: holderTwo,
      frame_id: frameId,
      gates_one: gatesOne,
      gates_two: gatesTwo,
      expiry_on_one: expiryOnOne,
      freed_before_lapse_ms: freedBeforeLapseMs,
      seen_by_two_ms: seenByTwoMs,
    };
  },

  /** A second page, in a second browser (a colleague down the hall), opened mid-frame
   * shows the same lines, from line 0. (Not a second tab of the same browser: over
   * plain HTTP/1.1 a browser keeps at most 6 connections to one host, and each tab's
   * streams hold one each; see the README.) */
  async midframe() {
    const one = await open();
    await waitConnected(one);
    await one.click(byId("start-frame"));
    const atLeast = options.open_second_at ?? 100;
    await until(one, (n) => (window.postfitDashboard.frame()?.count ?? 0) >= n, atLeast);
    step("first page has lines", await one.evaluate(() => window.postfitDashboard.frame().count));
    const two = await open(await launch());
    await waitConnected(two);
    const stateOfTwo = await two.textContent(byId("state"));
    check(stateOfTwo === "scanning", `the second page opened mid-frame (it shows ${stateOfTwo})`);
    const seenByOne = await one.evaluate(() => window.postfitDashboard.frame().count);
    await until(two, (n) => (window.postfitDashboard.frame()?.count ?? 0) >= n, seenByOne);
    const [a, b] = await Promise.all([one, two].map((p) => p.evaluate(() => window.postfitDashboard.frame())));
    check(a.id === b.id, `both pages show one frame (${a.id}, ${b.id})`);
    check(b.have[0] === 1, "the second page has line 0, sent before it opened");
    let common = 0;
    for (let l = 0; l < a.lines; l++) {
      if (!(a.have[l] && b.have[l])) continue;
      common++;
      for (let i = 0; i < a.pixels; i++) {
        const k = l * a.pixels + i;
        check(a.trace[k] === b.trace[k], `line ${l} pixel ${i}: ${a.trace[k]} vs ${b.trace[k]}`);
      }
    }
    check(common >= seenByOne, `${common} lines in common, the first page had ${seenByOne}`);
    await one.click(byId("cancel-job"));
    await waitIdle(one);
    await waitIdle(two);
    return { frame_id: a.id, common_lines: common, second_opened_after: seenByOne };
  },

  /** Tabs of one browser: a hidden tab closes its streams, so a fourth tab connects
   * beside three hidden ones (one host gets six HTTP/1.1 connections, and three
   * visible tabs hold two streams each), and a tab shown again comes back. */
  async tabs() {
    const setHidden = (page, hidden) =>
      page.evaluate((h) => {
        Object.defineProperty(document, "visibilityState", { value: h ? "hidden" : "visible", configurable: true });
        document.dispatchEvent(new Event("visibilitychange"));
      }, hidden);
    const hiddenTabs = [];
    for (let i = 0; i < 3; i++) {
      const page = await open();
      await waitConnected(page);
      await setHidden(page, true);
      await page.waitForSelector(`${byId("connection")}[data-state="paused"]`);
      hiddenTabs.push(page);
    }
    const front = await open();
    await waitConnected(front);
    const state = await front.textContent(byId("state"));
    check(state === "idle", `the fourth tab shows ${state}`);
    await setHidden(front, true);
    await front.waitForSelector(`${byId("connection")}[data-state="paused"]`);
    await setHidden(hiddenTabs[0], false);
    await hiddenTabs[0].waitForSelector(`${byId("connection")}[data-state="connected"]`);
    const paused = [];
    for (const p of hiddenTabs.slice(1)) paused.push(await p.getAttribute(byId("connection"), "data-state"));
    check(paused.every((s) => s === "paused"), `the tabs still hidden say ${paused}`);
    return { fourth_tab_state: state, still_hidden: paused };
  },

  /** With an observer token: controls disabled with the reason, a forced call refused. */
  async observer() {
    const page = await open();
    await page.waitForSelector(`${byId("token-input")}:visible`);
    await page.fill(byId("token-input"), options.token);
    await page.press(byId("token-input"), "Enter");
    await waitConnected(page);
    await until(page, () => document.getElementById("role")?.dataset.role === "observer");
    const role = await page.textContent("#role");
    const gates = {};
    for (const id of ["start-prescan", "start-frame", "cancel-job", "acquire-control", "release-control", "clear-fault", "settings-apply"]) {
      gates[id] = await page.evaluate((id) => {
        const b = document.querySelector(`[data-testid="${id}"]`);
        return { disabled: b.disabled, title: b.title };
      }, id);
      check(gates[id].disabled, `${id} is disabled`);
      check(gates[id].title.length > 0, `${id} says why`);
    }
    check(/observer/.test(gates["start-frame"].title), `start-frame's reason names the role: ${gates["start-frame"].title}`);
    check(/admin/.test(gates["settings-apply"].title), `settings-apply's reason names the role it needs: ${gates["settings-apply"].title}`);
    // Force the button on and click it: the daemon must refuse.
    await page.evaluate(() => {
      const b = document.querySelector('[data-testid="start-frame"]');
      b.disabled = false;
      b.click();
    });
    await until(page, () => /refused/.test(document.querySelector('[data-testid="message"]').textContent));
    const message = await page.textContent(byId("message"));
    check(/PERMISSION_DENIED/.test(message), `the refusal is shown: ${message}`);
    const url = page.url();
    check(!url.includes(options.token), "the token is not in the URL");
    const stored = await page.evaluate(() => ({ local: JSON.stringify(localStorage), session: sessionStorage.getItem("postfit.token") }));
    check(!stored.local.includes(options.token), "the token is not in localStorage");
    check(stored.session === options.token, "the token is in sessionStorage");
    const state = await page.textContent(byId("state"));
    return { role, message, state, gates };
  },

  /** A refused settings submit shows the error at its field and changes nothing. */
  async settings() {
    const page = await open();
    await waitConnected(page);
    const form = byId("settings-form");
    await until(page, () => document.querySelector('[name="pixels"]').value !== "");
    const before = await page.inputValue(`${form} [name="pixels"]`);
    await page.fill(`${form} [name="pixels"]`, String(options.bad_pixels ?? 1));
    await page.click(byId("settings-apply"));
    await until(page, () => document.querySelector('[data-testid="error-pixels"]').textContent !== "");
    const error = await page.textContent(byId("error-pixels"));
    const others = await page.evaluate(() =>
      [...document.querySelectorAll(".field-error")].filter((e) => e.dataset.testid !== "error-pixels" && e.textContent !== "").length,
    );
    check(others === 0, "no other field is marked");
    const note = await page.textContent(byId("settings-note"));
    const refusedField = () => document.querySelector('[name="pixels"]').classList.contains("refused");
    const marked = await page.evaluate(refusedField);
    // Corrected by hand: the refusal's message and mark go.
    await page.fill(`${form} [name="pixels"]`, before);
    const cleared = { error: await page.textContent(byId("error-pixels")), marked: await page.evaluate(refusedField) };
    return { before, error, note, marked, cleared };
  },

  /** The scope: idle first (on the real-time clock, the held drive), then with the
   * trigger on the line start during a frame: one whole line from its start. */
  async scope() {
    const page = await open();
    await waitConnected(page);
    const drawn = () => page.evaluate(() => window.postfitDashboard.scope());
    const result = {};
    if (options.idle) {
      await until(page, () => (window.postfitDashboard.scope()?.x.length ?? 0) >= 5);
      result.idle = await drawn();
      return result;
    }
    await page.check(byId("scope-trigger"));
    await page.click(byId("start-frame"));
    await until(page, () => document.querySelector('[data-testid="scope-trigger-state"]').textContent.startsWith("line of"), undefined);
    result.state = await page.textContent(byId("scope-trigger-state"));
    result.line = await drawn();
    result.axis_label_triggered = true;
    return result;
  },

  /** A frame cancelled mid-way: the page says it was not kept, not as a refused
   * call, and the frame panel goes back to the newest stored frame. */
  async cancel() {
    const page = await open();
    await waitConnected(page);
    await until(page, (id) => document.querySelector('[data-testid="frame-id"]').textContent === id, options.stored);
    await page.click(byId("start-frame"));
    await until(page, (stored) => {
      const id = document.querySelector('[data-testid="frame-id"]').textContent;
      return id !== stored && Number(document.querySelector('[data-testid="frame-lines"]').dataset.count ?? 0) >= 2;
    }, options.stored);
    const live = await page.textContent(byId("frame-id"));
    // Every message shown from here on, with its kind.
    await page.evaluate(() => {
      const m = document.querySelector('[data-testid="message"]');
      window.shownMessages = [];
      new MutationObserver(() => window.shownMessages.push({ text: m.textContent, kind: m.dataset.kind })).observe(m, { childList: true, characterData: true, subtree: true, attributes: true });
    });
    await page.click(byId("cancel-job"));
    await waitIdle(page);
    await until(page, (stored) => document.querySelector('[data-testid="frame-id"]').textContent === stored, options.stored);
    await until(page, () => window.shownMessages.some((m) => m.text.includes("not kept")));
    const messages = await page.evaluate(() => window.shownMessages);
    return { live, shown: await page.textContent(byId("frame-id")), messages };
  },

  /** The settings form's preview of the values being typed: the daemon's answer
   * for them before Apply, a refusal said at its field, nothing applied. */
  async preview() {
    const page = await open();
    await waitConnected(page);
    const form = byId("settings-form");
    const head = () => page.evaluate(() => document.querySelector('[data-testid="settings-preview"] .preview-head')?.textContent ?? "");
    await until(page, () => document.querySelector('[data-testid="settings-preview"]').dataset.state === "shown");
    const texts = (id) => page.evaluate((id) => [...document.querySelectorAll(`[data-testid="${id}"]`)].map((e) => e.textContent), id);
    const shown = async () => ({
      head: await head(),
      gains: await texts("preview-gains"),
      overhead: await texts("preview-overhead"),
      drift_rate: await texts("preview-drift-rate"),
      noise: await texts("preview-noise"),
      here: await texts("preview-here"),
      warnings: await texts("preview-warning"),
    });
    const result = { in_force: await shown() };
    await page.fill(`${form} [name="range_um"]`, String(options.range_um));
    await page.fill(`${form} [name="line_rate_hz"]`, String(options.line_rate_hz));
    await until(page, (want) => document.querySelector('[data-testid="settings-preview"] .preview-head')?.textContent === want, options.head);
    result.typed = await shown();
    await page.fill(`${form} [name="range_um"]`, "-1");
    await until(page, () => document.querySelector('[data-testid="settings-preview"]').dataset.state === "refused");
    result.refused = {
      preview: await page.textContent(byId("settings-preview")),
      field: await page.textContent(byId("error-range_um")),
    };
    return result;
  },

  /** A frame whose heights are all the same (the caller's settings image between the
   * grating's squares): one colour, a bar that says "flat: …" in that colour, the y
   * axis from the y offset; then the y offset in the settings form: a value off the y
   * stroke is refused at its field, one inside applied. */
  async flat() {
    const page = await open();
    await waitConnected(page);
    const before = await page.evaluate(() => window.postfitDashboard.frame()?.id ?? "");
    await page.click(byId("start-frame"));
    const frameId = await waitFrameComplete(page, before);
    await waitIdle(page);
    await until(page, (id) => document.querySelector('[data-testid="frame-id"]').textContent === id, frameId);
    await until(page, () => document.querySelector('[data-testid="colour-bar"]').dataset.flat === "true");
    const { rgba } = await canvasPositions(page);
    const bar = await page.evaluate(() => {
      const c = document.querySelector('[data-testid="colour-bar"]');
      return Array.from(c.getContext("2d").getImageData(0, 0, c.width, c.height).data);
    });
    const colours = (data) => [...new Set(Array.from({ length: data.length / 4 }, (_, i) => data.slice(i * 4, i * 4 + 3).join(",")))];
    const text = async (id) => (await page.textContent(byId(id))) ?? "";
    const result = {
      frame_id: frameId,
      bar_max: await text("bar-max"),
      bar_min: await text("bar-min"),
      bar_colours: colours(bar),
      trace_colours: colours(rgba),
      middle: LUT[128].join(","),
      // The ticks: their values, and where each sits along its axis.
      xticks: await page.evaluate(() => [...document.querySelectorAll('[data-testid="trace-xaxis"] .tick')].map((t) => [Number(t.dataset.value), t.style.left, t.textContent])),
      yticks: await page.evaluate(() => [...document.querySelectorAll('[data-testid="trace-yaxis"] .tick')].map((t) => [Number(t.dataset.value), t.style.top, t.textContent])),
      bar_ticks: await page.evaluate(() => document.querySelector('[data-testid="bar-ticks"]').dataset.ticks ?? ""),
    };
    if (options.screenshot) {
      mkdirSync(dirname(options.screenshot), { recursive: true });
      await page.screenshot({ path: options.screenshot, fullPage: true });
    }
    const form = byId("settings-form");
    result.y_field = await page.inputValue(`${form} [name="y_offset_um"]`);
    await page.fill(`${form} [name="y_offset_um"]`, String(options.bad_y_offset_um));
    await page.click(byId("settings-apply"));
    await until(page, () => document.querySelector('[data-testid="error-y_offset_um"]').textContent !== "");
    result.y_error = await text("error-y_offset_um");
    result.y_note = await text("settings-note");
    await page.fill(`${form} [name="y_offset_um"]`, String(options.good_y_offset_um));
    await page.click(byId("settings-apply"));
    await until(page, () => document.querySelector('[data-testid="settings-note"]').textContent === "applied");
    result.y_field_after = await page.inputValue(`${form} [name="y_offset_um"]`);
    return result;
  },

  /** The page says "disconnected" while the daemon is away and comes back. */
  async restart() {
    const page = await open();
    await waitConnected(page);
    // From here until the page is connected again the daemon is stopped: the page's
    // reconnection attempts are refused, as they should be.
    daemonAway = true;
    step("connected");
    await page.waitForSelector(`${byId("connection")}[data-state="disconnected"]`);
    const text = await page.textContent(byId("connection"));
    check(text === "disconnected", `the page says ${text}`);
    step("disconnected");
    await waitForStdin("GO");
    await page.waitForSelector(`${byId("connection")}[data-state="connected"]`);
    daemonAway = false;
    const state = await page.textContent(byId("state"));
    return { disconnected_text: text, state_after: state, refused_while_away: refusedWhileAway.length };
  },

  /** Figures for BENCHMARKS.md and the README's screenshot: time to the first status
   * painted over several loads; then a frame the caller starts (real-time clock), a
   * screenshot mid-frame, and when each line was painted (wall clock, ms). */
  async bench() {
    const firstStatusMs = [];
    for (let i = 0; i < (options.loads ?? 5); i++) {
      const page = await open();
      await waitConnected(page);
      firstStatusMs.push(await page.evaluate(() => performance.getEntriesByName("postfit:first-status-painted")[0]?.startTime ?? null));
      await page.close();
    }
    const page = await open();
    await waitConnected(page);
    step("ready");
    await waitForStdin("GO");
    await until(page, (n) => (window.postfitDashboard.frame()?.count ?? 0) >= n && document.querySelector('[data-testid="state"]').dataset.state === "scanning", options.at_line ?? 32);
    // The settings fields the screenshot shows, for the check that it has them all.
    let shownFields = [];
    if (options.screenshot) {
      mkdirSync(dirname(options.screenshot), { recursive: true });
      await page.screenshot({ path: options.screenshot, fullPage: true });
      shownFields = await page.evaluate(() => [...document.querySelectorAll('[data-testid="settings-form"] [data-field]')].map((e) => e.dataset.field));
    }
    const frameId = await waitFrameComplete(page);
    const painted = await page.evaluate(() => {
      const l = window.postfitDashboard.latency();
      return l.paintedMs.map((t) => (t === undefined ? null : l.timeOrigin + t));
    });
    return { first_status_ms: firstStatusMs, frame_id: frameId, painted_epoch_ms: painted, shown_fields: shownFields };
  },

  /** 50 frames in a row in one page: the JS heap stays bounded. */
  async heap() {
    const page = await open();
    await waitConnected(page);
    const frames = options.frames ?? 50;
    const heap = [];
    const snapshots = [];
    let last = await page.evaluate(() => window.postfitDashboard.frame()?.id ?? "");
    for (let i = 1; i <= frames; i++) {
      await page.waitForSelector(`${byId("start-frame")}:enabled`);
      await page.click(byId("start-frame"));
      last = await waitFrameComplete(page, last);
      await waitIdle(page);
      if (i === 5 || i % 10 === 0) heap.push({ frame: i, bytes: await heapBytes(page) });
      if (options.snapshot && i === 5) snapshots.push(await heapByName(page));
    }
    if (options.snapshot) {
      const after = await heapByName(page);
      const grew = [...after].map(([k, [size, count]]) => [k, size - (snapshots[0].get(k)?.[0] ?? 0), count - (snapshots[0].get(k)?.[1] ?? 0)]);
      grew.sort((a, b) => b[1] - a[1]);
      console.log("GREW " + JSON.stringify(grew.slice(0, 25)));
    }
    // The gallery is ListFrames' first page: the newest 12, with a way to the older
    // pages when there are more; it pages back and forth by ListFrames' tokens.
    await page.waitForSelector(`${byId("frames-list")} li:first-child[data-frame-id="${last}"]`);
    const shownIds = () => page.evaluate(() => [...document.querySelectorAll('[data-testid="frames-list"] li')].map((li) => li.dataset.frameId));
    const olderShown = () => page.evaluate(() => !document.querySelector('[data-testid="frames-older"]').hidden);
    const first = await shownIds();
    const gallery = { shown: first.length, more: await olderShown() };
    check(gallery.shown === Math.min(frames, 12), `the gallery shows ${gallery.shown} of ${frames} frames`);
    check(gallery.more === frames > 12, `the way to older frames is ${gallery.more ? "shown" : "hidden"} for ${frames} frames`);
    if (gallery.more) {
      const n = (id) => Number(id.replace("frame-", ""));
      await page.click(byId("frames-older"));
      await until(page, (id) => document.querySelector('[data-testid="frames-list"] li')?.dataset.frameId !== id, first[0]);
      const second = await shownIds();
      const want = Array.from({ length: Math.min(12, frames - 12) }, (_, i) => n(last) - 12 - i);
      check(JSON.stringify(second.map(n)) === JSON.stringify(want), `page 2 holds ${second} (want ${want})`);
      await page.click(byId("frames-newer"));
      await page.waitForSelector(`${byId("frames-list")} li:first-child[data-frame-id="${last}"]`);
      gallery.second_page = second;
      gallery.back_on_first = (await shownIds())[0] === last;
    }
    return { frames, heap, gallery };
  },

  /** The gallery filtered by drive mode and by date, by the daemon: what each
   * filter shows, and every frame again after "every frame". */
  async filter() {
    const page = await open();
    await waitConnected(page);
    const shownIds = () => page.evaluate(() => [...document.querySelectorAll('[data-testid="frames-list"] li')].map((li) => li.dataset.frameId));
    const more = () => page.evaluate(() => document.querySelector('[data-testid="frames-more"]').textContent);
    // Waits until the gallery shows the answer to the filter the form holds now
    // (the page marks its list with the filter it was asked for).
    const settled = () =>
      until(page, () => {
        const form = ["filter-mode", "filter-from", "filter-to"].map((id) => document.querySelector(`[data-testid="${id}"]`).value).join("|");
        return document.querySelector('[data-testid="frames-list"]').dataset.filter === form;
      });
    await page.waitForSelector(`${byId("frames-list")} li`);
    await settled();
    const shown = { all: await shownIds() };
    await page.selectOption(byId("filter-mode"), "2");
    await settled();
    shown.open_loop = await shownIds();
    await page.selectOption(byId("filter-mode"), "0");
    await page.fill(byId("filter-from"), options.day);
    await page.fill(byId("filter-to"), options.day);
    await settled();
    shown.day = await shownIds();
    await page.selectOption(byId("filter-mode"), "2");
    await settled();
    shown.open_loop_that_day = await shownIds();
    // "From" after "to" for a moment: said in the page, not asked of the daemon.
    await page.fill(byId("filter-from"), options.empty_day);
    await settled();
    shown.reversed_text = await more();
    await page.fill(byId("filter-to"), options.empty_day);
    await settled();
    shown.empty_day = await shownIds();
    shown.empty_text = await more();
    await page.click(byId("filter-clear"));
    await settled();
    shown.cleared = await shownIds();
    return shown;
  },
};

let code = 0;
try {
  const run = scenarios[scenario];
  if (!run) throw new Error(`no scenario ${scenario}`);
  const result = await run();
  result.console_errors = consoleErrors;
  console.log(`RESULT ${JSON.stringify(result)}`);
} catch (e) {
  console.log(`FAILED ${e?.stack ?? e}`);
  for (const [i, p] of pages.entries()) {
    const seen = await p
      .evaluate(() => ({
        connection: document.querySelector('[data-testid="connection"]')?.textContent,
        state: document.querySelector('[data-testid="state"]')?.textContent,
        message: document.querySelector('[data-testid="message"]')?.textContent,
        frame: (({ id, count, lines } = window.postfitDashboard?.frame() ?? {}) => ({ id, count, lines }))(),
      }))
      .catch((err) => String(err));
    console.log(`page ${i}: ${JSON.stringify(seen)}`);
  }
  if (consoleErrors.length) console.log(`console errors: ${JSON.stringify(consoleErrors)}`);
  code = 1;
} finally {
  for (const ctx of contexts) await ctx.close().catch(() => undefined);
  for (const dir of userDataDirs) rmSync(dir, { recursive: true, force: true });
  stdin.close();
}
process.exit(code);

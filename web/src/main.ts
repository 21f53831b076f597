// The lab dashboard: status, controls, the frame being acquired, the scope, the fit,
// the scan settings and the stored frames, live, from postfitd's public gRPC-Web API.
import "uplot/dist/uPlot.min.css";
import "./app.css";

import { timestampDate, timestampFromDate } from "@bufbuild/protobuf/wkt";
import { Code, ConnectError } from "@connectrpc/connect";
import { authHeaders, describe, isUnauthenticated, lastWords, scanner, setToken, token, whoAmI, type WhoAmI } from "./api";
import { $, delay, setText } from "./dom";
import { barLabels, Channel, displaySide, draw, drawColourBar, lengthText, niceLength, renderTicks, trim } from "./image";
import { FitPanel, volts } from "./fit";
import { Scope } from "./scope";
import { SettingsForm } from "./settings";
import {
  ClockKind,
  DriveMode,
  EventKind,
  FaultSeverity,
  type Frame,
  type FrameLine,
  JobKind,
  JobState,
  ScannerState,
  type Status,
  type StatusEvent,
} from "./gen/postfit/v1/scanner_pb";
import type { Timestamp } from "@bufbuild/protobuf/wkt";

// ------------------------------------------------------------------ state of the tab

/** What the page knows, from the last status and this tab's own lease. */
const tab = {
  status: undefined as Status | undefined,
  connected: false,
  who: null as WhoAmI | null,
  /** This tab's lease: kept in sessionStorage so that a reload keeps it. */
  lease: loadLease(),
  /** The name this tab acquires control under (unique per tab). */
  holder: holderName(),
};

interface Lease {
  id: string;
  holder: string;
  expiresMs: number;
}

function loadLease(): Lease | null {
  try {
    const raw = sessionStorage.getItem("postfit.lease");
    return raw ? (JSON.parse(raw) as Lease) : null;
  } catch {
    return null;
  }
}

function saveLease(lease: Lease | null): void {
  tab.lease = lease;
  if (lease) sessionStorage.setItem("postfit.lease", JSON.stringify(lease));
  else sessionStorage.removeItem("postfit.lease");
}

function holderName(): string {
  let id = sessionStorage.getItem("postfit.tab");
  if (!id) {
    id = Math.random().toString(36).slice(2, 8);
    sessionStorage.setItem("postfit.tab", id);
  }
  return `dashboard ${id}`;
}

/** The lease id to send with a mutating call: ours while we hold it. */
function leaseId(): string {
  return tab.lease && ownsLease() ? tab.lease.id : "";
}

function ownsLease(): boolean {
  return !!tab.lease && tab.status?.controlHolder === tab.lease.holder;
}

// ------------------------------------------------------------------ messages

function say(text: string, error = false): void {
  const m = $("message");
  m.textContent = text;
  m.classList.toggle("error", error);
  m.dataset.kind = error ? "error" : "info";
}

/** Runs a mutating call from a button, showing its refusal next to the controls. */
async function command<T>(what: string, call: () => Promise<T>, said: (answer: T) => string = () => "done"): Promise<void> {
  try {
    say(`${what}: ${said(await call())}`);
  } catch (e) {
    say(`${what} refused: ${describe(e)}`, true);
  }
}

// ------------------------------------------------------------------ status

const STATE_NAMES: Record<number, string> = {
  [ScannerState.IDLE]: "idle",
  [ScannerState.PRESCANNING]: "prescanning",
  [ScannerState.FITTING]: "fitting",
  [ScannerState.SCANNING]: "scanning",
  [ScannerState.PARKING]: "parking",
  [ScannerState.FAULT]: "fault",
};

const SEVERITY_NAMES: Record<number, string> = {
  [FaultSeverity.WARNING]: "warning",
  [FaultSeverity.ERROR]: "error",
  [FaultSeverity.CRITICAL]: "critical",
};

function setConnection(state: "connecting" | "connected" | "disconnected" | "paused", why = ""): void {
  const c = $("connection");
  c.dataset.state = state;
  c.textContent = state;
  c.title = why;
}

function jobRunning(s: Status | undefined): boolean {
  const j = s?.job;
  return !!j && (j.state === JobState.QUEUED || j.state === JobState.RUNNING);
}

let painted = false;

function renderStatus(): void {
  const s = tab.status;
  if (!s) return;
  if (!painted) {
    painted = true;
    // For the benchmark: navigation to the first status on the page.
    requestAnimationFrame(() => performance.mark("postfit:first-status-painted"));
  }
  const state = $("state");
  state.textContent = STATE_NAMES[s.state] ?? "unknown";
  state.dataset.state = STATE_NAMES[s.state] ?? "unknown";
  const job = s.job;
  setText("job", job ? `${job.id} (${job.kind === JobKind.FRAME ? "frame" : "prescan"})` : "none");
  setText("phase", job?.phase || "–");
  const progress = job ? job.progress : 0;
  ($("progress-bar") as HTMLProgressElement).value = progress;
  setText("progress", job ? `${(progress * 100).toFixed(1)} %` : "–");
  const fault = $("fault");
  if (s.fault) {
    const severity = SEVERITY_NAMES[s.fault.severity] ?? "fault";
    fault.textContent = `${severity}: ${s.fault.reason}`;
    fault.dataset.severity = severity;
  } else {
    fault.textContent = "none";
    fault.dataset.severity = "none";
  }
  const holder = s.controlHolder;
  setText("lease-holder", holder === undefined ? "free" : ownsLease() ? `${holder} (this tab)` : holder);
  // Every page shows when the lease expires (the daemon's, renewals included).
  setText("lease-expiry", s.controlExpiresAt ? `expires ${timestampDate(s.controlExpiresAt).toLocaleTimeString()}` : "");
  setText("frames-completed", `${s.framesCompleted} since start`);
  const clock = s.device?.clock === ClockKind.VIRTUAL ? "virtual clock" : s.device?.clock === ClockKind.REALTIME ? "real-time clock" : "";
  setText("clock", `${s.device?.kind ?? ""} · ${clock}`);
  renderControls();
}

// ------------------------------------------------------------------ controls

/** Enables `id` or disables it with the reason as its tooltip. */
function gate(id: string, reason: string | null): void {
  const b = $(id) as HTMLButtonElement;
  b.disabled = reason !== null;
  b.title = reason ?? "";
  const wrap = b.parentElement;
  if (wrap?.classList.contains("wrap")) wrap.title = reason ?? "";
  b.dataset.reason = reason ?? "";
}

/** Why this tab may not command at all, or null. */
function commandRefusal(): string | null {
  if (!tab.connected) return "disconnected from postfitd";
  if (tab.who && tab.who.role === "observer") return `your token (${tab.who.name}) has the observer role: commands need operator`;
  if (tab.who === null && tab.status) return "no accepted token";
  const holder = tab.status?.controlHolder;
  if (holder !== undefined && !ownsLease()) return `control is held by ${holder}`;
  if (tab.status?.fault?.severity === FaultSeverity.CRITICAL) return "the device is gone (CRITICAL fault): restart postfitd";
  return null;
}

function renderControls(): void {
  const s = tab.status;
  const base = commandRefusal();
  const running = jobRunning(s);
  const busy = running ? `a job is running (${s?.job?.id})` : null;
  gate("start-prescan", base ?? busy);
  gate("start-frame", base ?? busy);
  gate("cancel-job", base ?? (running ? null : "no job is running"));
  gate("clear-fault", base ?? (s?.fault ? (s.fault.severity === FaultSeverity.CRITICAL ? "a CRITICAL fault needs a restart" : null) : "no fault"));
  const roleRefusal = !tab.connected
    ? "disconnected from postfitd"
    : tab.who?.role === "observer"
      ? `your token (${tab.who.name}) has the observer role: the lease needs operator`
      : null;
  const holder = s?.controlHolder;
  gate("acquire-control", roleRefusal ?? (ownsLease() ? "this tab holds control" : holder !== undefined ? `control is held by ${holder}` : null));
  gate("renew-control", roleRefusal ?? (ownsLease() ? null : "this tab holds no lease"));
  gate("release-control", roleRefusal ?? (ownsLease() ? null : "this tab holds no lease"));
  gate("settings-apply", settingsRefusal());
}

/** Why this tab may not change the scan settings, or null: they need the admin role. */
function settingsRefusal(): string | null {
  if (!tab.connected) return "disconnected from postfitd";
  if (tab.who && tab.who.role !== "admin") return `your token (${tab.who.name}) has the ${tab.who.role} role: scan settings need admin`;
  if (tab.who === null && tab.status) return "no accepted token";
  const holder = tab.status?.controlHolder;
  if (holder !== undefined && !ownsLease()) return `control is held by ${holder}`;
  return null;
}

const LEASE_S = 30;
let renewTimer: number | undefined;

function keepLease(): void {
  window.clearTimeout(renewTimer);
  if (!tab.lease) return;
  // Renewed at a third of its duration: two renewals may fail before it lapses.
  renewTimer = window.setTimeout(() => void renew(false), (LEASE_S / 3) * 1000);
}

async function acquire(): Promise<void> {
  await command("Acquire control", async () => {
    const l = await scanner.acquireControl({ holder: tab.holder, durationS: LEASE_S });
    saveLease({ id: l.leaseId, holder: l.holder, expiresMs: l.expiresAt ? timestampDate(l.expiresAt).getTime() : 0 });
    keepLease();
  });
  renderStatus();
}

async function renew(byHand: boolean): Promise<void> {
  const lease = tab.lease;
  if (!lease) return;
  try {
    const l = await scanner.renewControl({ leaseId: lease.id, durationS: LEASE_S });
    saveLease({ id: l.leaseId, holder: l.holder, expiresMs: l.expiresAt ? timestampDate(l.expiresAt).getTime() : 0 });
    if (byHand) say("Renew control: done");
    keepLease();
  } catch (e) {
    if (!tab.connected) {
      keepLease();
      return;
    }
    say(`the lease could not be renewed: ${describe(e)}`, true);
    saveLease(null);
  }
  renderStatus();
}

async function release(): Promise<void> {
  const lease = tab.lease;
  if (!lease) return;
  await command("Release control", () => scanner.releaseControl({ leaseId: lease.id }));
  saveLease(null);
  window.clearTimeout(renewTimer);
  renderStatus();
}

function wireControls(): void {
  // A start is answered when the job is queued, not when it ends: the status follows it.
  const started = (job: { id: string }) => `job ${job.id} started`;
  $("start-prescan").addEventListener("click", () => void command("Start prescan", () => scanner.startPrescan({ leaseId: leaseId() }), started));
  $("start-frame").addEventListener("click", () => void command("Start frame", () => scanner.startFrame({ leaseId: leaseId() }), started));
  $("cancel-job").addEventListener("click", () => {
    const id = tab.status?.job?.id ?? "";
    void command("Cancel", () => scanner.cancelJob({ id, leaseId: leaseId() }));
  });
  $("clear-fault").addEventListener("click", () => void command("Clear fault", () => scanner.clearFault({ leaseId: leaseId() })));
  $("acquire-control").addEventListener("click", () => void acquire());
  $("renew-control").addEventListener("click", () => void renew(true));
  $("release-control").addEventListener("click", () => void release());
  $("frames-older").addEventListener("click", () => void olderPage());
  const filter = $("frames-filter") as HTMLFormElement;
  filter.addEventListener("change", () => void firstPage());
  // After the reset has cleared the fields.
  filter.addEventListener("reset", () => setTimeout(() => void firstPage()));
  filter.addEventListener("submit", (e) => e.preventDefault());
  $("frames-newer").addEventListener("click", () => void newerPage());
  window.addEventListener("pagehide", () => {
    // A tab that goes away gives its lease back (best effort, on a call that outlives
    // the page; it would lapse anyway).
    if (tab.lease && ownsLease()) void lastWords.releaseControl({ leaseId: tab.lease.id }).catch(() => undefined);
  });
}

// ------------------------------------------------------------------ auth

let tokenGiven: (() => void) | null = null;

function askToken(why: string): Promise<void> {
  const form = $("token-form") as HTMLFormElement;
  form.hidden = false;
  say(why, true);
  ($("token-input") as HTMLInputElement).focus();
  return new Promise((resolve) => (tokenGiven = resolve));
}

function wireToken(): void {
  const form = $("token-form") as HTMLFormElement;
  form.addEventListener("submit", (ev) => {
    ev.preventDefault();
    const input = $("token-input") as HTMLInputElement;
    setToken(input.value.trim());
    input.value = "";
    form.hidden = true;
    tokenGiven?.();
    tokenGiven = null;
  });
  $("forget-token").addEventListener("click", () => {
    setToken("");
    location.reload();
  });
}

async function refreshWho(): Promise<boolean> {
  try {
    tab.who = await whoAmI();
  } catch (e) {
    // Not a refusal (that is a null answer): the daemon could not say. The page goes
    // on with what it knew, and says so.
    say(`could not ask the daemon who this tab is: ${describe(e)}`, true);
    return true;
  }
  const role = $("role");
  if (tab.who) {
    role.textContent = tab.who.auth ? `${tab.who.name} · ${tab.who.role}` : "no auth · admin";
    role.dataset.role = tab.who.role;
    ($("forget-token") as HTMLButtonElement).hidden = !tab.who.auth;
    return true;
  }
  role.textContent = "";
  return false;
}

// ------------------------------------------------------------------ the frame

/** A frame shown in the frame panel: live from WatchFrame or loaded with GetFrame. */
class FrameView {
  readonly trace: Channel;
  readonly retrace: Channel;
  private pending = new Set<number>();
  private full = true;
  private scheduled = false;
  /** For the latency figure: when each line arrived and was painted (ms, page clock). */
  readonly arrivedMs: number[] = [];
  readonly paintedMs: number[] = [];

  constructor(
    readonly id: string,
    readonly pixels: number,
    readonly lines: number,
  ) {
    this.trace = new Channel(pixels, lines);
    this.retrace = new Channel(pixels, lines);
    setText("frame-id", id);
    const side = displaySide(pixels, lines, 256);
    for (const name of ["frame-trace", "frame-retrace"]) {
      const c = $(name) as HTMLCanvasElement;
      c.width = pixels;
      c.height = lines;
      c.getContext("2d")?.clearRect(0, 0, pixels, lines);
      c.style.width = `${side}px`;
      c.style.height = `${side}px`;
      c.dataset.frameId = id;
    }
    this.renderLines();
  }

  addLine(line: FrameLine): void {
    this.arrivedMs[line.line] = performance.now();
    const grewT = this.trace.setLine(line.line, line.traceUm);
    const grewR = this.retrace.setLine(line.line, line.retraceUm);
    if (grewT || grewR) this.full = true;
    this.pending.add(line.line);
    this.schedule();
  }

  fill(frame: Frame): void {
    for (let l = 0; l < this.lines; l++) {
      if (this.trace.have[l] && this.retrace.have[l]) continue;
      this.trace.setLine(l, frame.traceUm.slice(l * this.pixels, (l + 1) * this.pixels));
      this.retrace.setLine(l, frame.retraceUm.slice(l * this.pixels, (l + 1) * this.pixels));
    }
    this.full = true;
    this.schedule();
  }

  private schedule(): void {
    if (this.scheduled) return;
    this.scheduled = true;
    requestAnimationFrame(() => this.paint());
  }

  private paint(): void {
    this.scheduled = false;
    const rows = this.full ? undefined : [...this.pending];
    draw($("frame-trace") as HTMLCanvasElement, this.trace, rows);
    draw($("frame-retrace") as HTMLCanvasElement, this.retrace, rows);
    const now = performance.now();
    for (const l of rows ?? this.pending) if (this.paintedMs[l] === undefined) this.paintedMs[l] = now;
    this.pending.clear();
    this.full = false;
    this.renderLines();
  }

  renderLines(): void {
    const n = this.trace.count();
    const s = tab.status;
    let left = "";
    const job = s?.job;
    const rate = s?.fit?.settings?.lineRateHz ?? settingsForm?.current?.lineRateHz ?? 0;
    if (job && jobRunning(s) && job.kind === JobKind.FRAME && n < this.lines && rate > 0) {
      left = `, ≈ ${trim((this.lines - n) / rate)} s left (device time)`;
    }
    const el = $("frame-lines");
    // Lines received (the phase names the line being imaged: one more while scanning).
    el.textContent = `${n} of ${this.lines} lines${left}`;
    el.dataset.count = String(n);
    el.dataset.lines = String(this.lines);
    const lo = Math.min(this.trace.min, this.retrace.min);
    const hi = Math.max(this.trace.max, this.retrace.max);
    if (Number.isFinite(lo) && Number.isFinite(hi)) {
      // Each image has its own range; the bar gives the trace's (the retrace's in the
      // title); a flat trace gets a flat bar that says so.
      const bar = barLabels(this.trace.min, this.trace.max);
      setText("bar-max", bar.top);
      setText("bar-min", bar.bottom);
      const canvas = $("colour-bar") as HTMLCanvasElement;
      if (canvas.dataset.flat !== String(bar.flat)) drawColourBar(canvas, bar.flat);
      // Ticked in nm from the trace's lowest height (bottom) to its highest (top).
      renderTicks($("bar-ticks"), this.trace.min * 1000, this.trace.max * 1000, "from-bottom", trim, 5);
      $("colour-bar").title = `trace ${trim(this.trace.min * 1000)}…${trim(this.trace.max * 1000)} nm; retrace ${trim(this.retrace.min * 1000)}…${trim(this.retrace.max * 1000)} nm`;
    }
  }
}

let view: FrameView | null = null;
let watching: { job: string; abort: AbortController } | null = null;
/** Counts what took the frame panel (a live frame's first line, a stored frame asked
 * for): an answer that comes after something newer took the panel is not shown, so a
 * slow GetFrame of an older frame cannot put it back over a newer one. */
let panelTaken = 0;

/** Axes in µm and the scale bar for a frame of `range_um` around `offset_um` in x and
 * `y_offset_um` in y (line 0, the smallest y, at the top). */
function renderAxes(rangeUm: number, offsetUm: number, yOffsetUm: number, pixels: number, lines: number): void {
  const [x0, x1] = [offsetUm - rangeUm / 2, offsetUm + rangeUm / 2];
  const [y0, y1] = [yOffsetUm - rangeUm / 2, yOffsetUm + rangeUm / 2];
  for (const ch of ["trace", "retrace"]) {
    renderTicks($(`${ch}-xaxis`), x0, x1, "x");
    renderTicks($(`${ch}-yaxis`), y0, y1, "from-top", trim, 5);
  }
  const widthPx = displaySide(pixels, lines, 256);
  const bar = niceLength(rangeUm / 3);
  ($("scale-bar") as HTMLElement).style.width = `${Math.round((bar / rangeUm) * widthPx)}px`;
  setText("scale-label", lengthText(bar));
}

/** Follows the lines of the FRAME job `job` into a live view. */
async function watchFrame(job: string): Promise<void> {
  if (watching?.job === job) return;
  watching?.abort.abort();
  const abort = new AbortController();
  watching = { job, abort };
  let frameId = "";
  try {
    for await (const line of scanner.watchFrame({ id: job }, { signal: abort.signal })) {
      if (!view || view.id !== line.frameId) {
        panelTaken++;
        view = new FrameView(line.frameId, line.traceUm.length, line.lines);
        const st = settingsForm?.current;
        if (st) renderAxes(st.rangeUm ?? 0, st.offsetUm ?? 0, st.yOffsetUm ?? 0, line.traceUm.length, line.lines);
        clearFrameMeta();
      }
      frameId = line.frameId;
      view.addLine(line);
    }
  } catch (e) {
    if (abort.signal.aborted) return;
    // A job that ends without its frame (cancelled, failed) ends the stream so, as
    // documented: said as what happened, not as a refused call.
    const ended = e instanceof ConnectError && (e.code === Code.Aborted || e.code === Code.FailedPrecondition);
    if (ended) say(`${frameId || job}: not kept (${(e as ConnectError).rawMessage})`);
    else say(`frame lines: ${describe(e)}`, true);
  } finally {
    if (watching?.abort === abort) watching = null;
  }
  if (frameId && view?.id === frameId) {
    // The frame is complete (or its job ended): fill any line missed, show the record.
    const shown = view;
    try {
      const frame = await scanner.getFrame({ id: frameId, includePixels: shown.trace.count() < shown.lines });
      if (view !== shown) return; // a newer frame has the panel
      if (frame.traceUm.length) shown.fill(frame);
      showFrameMeta(frame);
    } catch {
      // A cancelled frame is never stored: the panel goes back to the newest stored
      // frame, as when no frame runs.
      if (view === shown) await showNewestStored(frameId);
    }
  }
}

/** Shows the newest stored frame (after `gone`, a frame that was not kept), or says
 * that `gone` was not kept when none is stored. */
async function showNewestStored(gone: string): Promise<void> {
  try {
    const page = await scanner.listFrames({ pageSize: 1 });
    const newest = page.frames[0]?.id;
    if (newest) {
      await showStoredFrame(newest);
      return;
    }
  } catch (e) {
    say(`the frame list could not be loaded: ${describe(e)}`, true);
  }
  setText("frame-lines", `${gone} was not kept`);
}

/** Shows stored frame `id` in the frame panel. */
async function showStoredFrame(id: string): Promise<void> {
  const asked = ++panelTaken;
  try {
    const frame = await scanner.getFrame({ id, includePixels: true });
    if (asked !== panelTaken) return; // something newer took the panel meanwhile
    if (jobRunning(tab.status) && watching) return; // the live frame has the panel
    view = new FrameView(frame.id, frame.pixels, frame.lines);
    view.fill(frame);
    renderAxes(frame.settings?.rangeUm ?? 0, frame.settings?.offsetUm ?? 0, frame.settings?.yOffsetUm ?? 0, frame.pixels, frame.lines);
    showFrameMeta(frame);
  } catch (e) {
    say(`frame ${id}: ${describe(e)}`, true);
  }
}

function clearFrameMeta(): void {
  $("frame-meta").replaceChildren();
  $("downloads").replaceChildren();
}

function showFrameMeta(frame: Frame): void {
  const dl = $("frame-meta");
  const rows: [string, string][] = [
    ["completed", frame.createdAt ? timestampDate(frame.createdAt).toLocaleString() : "–"],
    ["size", `${frame.pixels} × ${frame.lines} px, ${trim(frame.settings?.rangeUm ?? 0)} µm`],
    ["centre", `x ${trim(frame.settings?.offsetUm ?? 0)} µm, y ${trim(frame.settings?.yOffsetUm ?? 0)} µm`],
    ["line rate", `${trim(frame.servedLineRateHz)} Hz`],
    ["duration", `${trim(frame.durationS)} s (prescan ${trim(frame.prescanDurationS)} s)`],
    ["drive mode", modeName(frame.driveMode) || "–"],
    ["fit", frame.fit ? `order ${frame.fit.order}${frame.fit.locked ? ", locked" : ""}` : "none (not a postfit frame)"],
  ];
  if (frame.driftSincePreviousFitV !== undefined) rows.push(["drift since previous fit", `${volts(frame.driftSincePreviousFitV)} RMS`]);
  if (frame.truth) {
    rows.push(["position error", `${trim(frame.truth.rmsErrorNm)} nm RMS (${trim(frame.truth.rmsErrorPct)} %), max ${trim(frame.truth.maxErrorPct)} %`]);
    rows.push(["noise / ringing", `${trim(frame.truth.noiseRmsNm)} / ${trim(frame.truth.ringingRmsNm)} nm RMS`]);
    if (frame.truth.heightRmsErrorNm !== undefined) {
      const contrast = frame.truth.fineContrastRatio;
      rows.push([
        "image vs ideal",
        `height error ${trim(frame.truth.heightRmsErrorNm)} nm RMS; fine contrast ${contrast === undefined ? "not resolved" : trim(contrast)}`,
      ]);
    }
  }
  for (const w of frame.warnings) rows.push(["warning", w]);
  dl.replaceChildren(
    ...rows.flatMap(([k, v]) => {
      const dt = document.createElement("dt");
      dt.textContent = k;
      const dd = document.createElement("dd");
      dd.textContent = v;
      // A frame's warnings are what a person must not miss.
      if (k === "warning") for (const el of [dt, dd]) el.classList.add("warning");
      return [dt, dd];
    }),
  );
  const downloads = $("downloads");
  downloads.replaceChildren(
    ...frame.files.map((path) => {
      const name = path.split("/").pop() ?? path;
      const b = document.createElement("button");
      b.type = "button";
      b.textContent = `⤓ ${name}`;
      b.dataset.testid = "download";
      b.addEventListener("click", () => void download(frame.id, name));
      return b;
    }),
  );
}

/** Downloads a frame file through the authenticated HTTP route (a plain link could
 * not carry the token). */
async function download(id: string, name: string): Promise<void> {
  let blob: Blob;
  try {
    const response = await fetch(`/frames/${encodeURIComponent(id)}/${encodeURIComponent(name)}`, { headers: authHeaders() });
    if (!response.ok) {
      say(`download ${name}: HTTP ${response.status} ${await response.text()}`, true);
      return;
    }
    blob = await response.blob();
  } catch (e) {
    say(`download ${name} failed: ${describe(e)}`, true);
    return;
  }
  const url = URL.createObjectURL(blob);
  const a = document.createElement("a");
  a.href = url;
  a.download = name;
  a.click();
  setTimeout(() => URL.revokeObjectURL(url), 10_000);
}

// ------------------------------------------------------------------ gallery

const thumbs = new Map<string, HTMLCanvasElement>();
const GALLERY = 12;
/** The longest side of a thumbnail the daemon makes, pixels (the canvas is 96 px). */
const THUMB_SIDE = 128;

// The gallery is a page of ListFrames, GALLERY frames without their per-line arrays
// (it does not need them), filtered by the daemon by drive mode and date.

/** The gallery's filter, from its form: the drive mode, and the days from and to
 * (local dates, both included). */
function galleryFilter(): { driveMode: DriveMode; createdAfter?: Timestamp; createdBefore?: Timestamp } {
  const day = (id: string, after: number) => {
    const value = ($(id) as HTMLInputElement).value;
    if (!value) return undefined;
    const [y, m, d] = value.split("-").map(Number);
    return timestampFromDate(new Date(y, m - 1, d + after));
  };
  return {
    driveMode: Number(($("filter-mode") as HTMLSelectElement).value) as DriveMode,
    createdAfter: day("filter-from", 0),
    createdBefore: day("filter-to", 1),
  };
}

/** Whether the gallery shows every frame. */
function unfiltered(): boolean {
  const f = galleryFilter();
  return f.driveMode === DriveMode.UNSPECIFIED && !f.createdAfter && !f.createdBefore;
}

/** The first page of the filter as it is now. */
function firstPage(): Promise<void> {
  pagesBack.length = 0;
  pageToken = "";
  return refreshFrames();
}

/** The gallery's place in ListFrames' pages: the token of each page shown before
 * the current one (empty: the first page), newest first. */
const pagesBack: string[] = [];
let pageToken = "";
let nextToken = "";

/** The next older page of stored frames, remembering the way back. */
function olderPage(): Promise<void> {
  pagesBack.push(pageToken);
  pageToken = nextToken;
  return refreshFrames();
}

/** The page before this one (the newest at the end of the way back). */
function newerPage(): Promise<void> {
  pageToken = pagesBack.pop() ?? "";
  return refreshFrames();
}

/** The form's filter as text: what the gallery's `data-filter` says it shows. */
function filterText(): string {
  return ["filter-mode", "filter-from", "filter-to"].map((id) => ($(id) as HTMLInputElement).value).join("|");
}

/** Counts the gallery's requests: only the newest one's answer is shown. */
let framesAsked = 0;

async function refreshFrames(): Promise<void> {
  const asked = ++framesAsked;
  const list = $("frames-list");
  const filter = galleryFilter();
  const shows = filterText();
  if (filter.createdAfter && filter.createdBefore && timestampDate(filter.createdBefore) <= timestampDate(filter.createdAfter)) {
    list.replaceChildren();
    list.dataset.filter = shows;
    setText("frames-more", "the “to” date is before the “from” date");
    for (const id of ["frames-older", "frames-newer"]) ($(id) as HTMLButtonElement).hidden = true;
    return;
  }
  let frames: Frame[];
  let next: string;
  try {
    const page = await scanner.listFrames({ pageSize: GALLERY, pageToken, ...filter });
    frames = page.frames;
    next = page.nextPageToken;
  } catch (e) {
    if (asked === framesAsked) say(`the frame list could not be loaded: ${describe(e)}`, true);
    return;
  }
  // A filter changed or a page turned while this one was asked for: the newer
  // request's answer is the one to show.
  if (asked !== framesAsked) return;
  nextToken = next;
  const all = unfiltered();
  // A page's frames are the 12 after its token, whatever is saved meanwhile: the first
  // page follows new frames, an older one stays put (AIP-158).
  const page = pagesBack.length + 1;
  ($("frames-older") as HTMLButtonElement).hidden = nextToken === "";
  ($("frames-newer") as HTMLButtonElement).hidden = pagesBack.length === 0;
  setText(
    "frames-more",
    frames.length === 0
      ? all
        ? "no frames stored"
        : "no frame matches the filter"
      : page === 1 && nextToken === ""
        ? ""
        : `page ${page}${page === 1 ? " (the newest)" : ""}${nextToken === "" ? " (the oldest)" : ""}`,
  );
  const items = frames.map((f) => {
    const li = document.createElement("li");
    li.dataset.frameId = f.id;
    const b = document.createElement("button");
    b.type = "button";
    b.title = `show ${f.id}`;
    let thumb = thumbs.get(f.id);
    if (!thumb) {
      thumb = document.createElement("canvas");
      thumb.className = "thumb";
      thumbs.set(f.id, thumb);
      void loadThumb(f.id, thumb);
    }
    b.append(thumb, thumbLabel(f));
    b.addEventListener("click", () => void showStoredFrame(f.id));
    li.append(b);
    return li;
  });
  list.replaceChildren(...items);
  list.dataset.filter = shows;
  // Bounded: thumbnails of frames no longer listed are dropped.
  const shown = new Set(frames.map((f) => f.id));
  for (const id of [...thumbs.keys()]) if (!shown.has(id)) thumbs.delete(id);
  // Drift since the previous fit, from the newest frame.
  if (pagesBack.length === 0 && all) fitPanel?.setDrift(frames[0]?.driftSincePreviousFitV);
}

/** "postfit", "open loop", "closed loop" ("" for a value this page does not know). */
function modeName(mode: DriveMode): string {
  return DriveMode[mode]?.toLowerCase().replace("_", " ") ?? "";
}

/** What tells frames apart: id, size, range, rate, mode, error, warnings. */
function thumbLabel(f: Frame): HTMLElement {
  const label = document.createElement("span");
  label.className = "thumb-label";
  const mode = modeName(f.driveMode);
  const rate = f.servedLineRateHz || f.settings?.lineRateHz || 0;
  const error = f.truth ? ` · ${trim(f.truth.rmsErrorNm)} nm RMS` : "";
  const when = f.createdAt ? timestampDate(f.createdAt) : undefined;
  const lines = [
    `${f.id} · ${f.pixels}×${f.lines}${when ? ` · ${when.toLocaleDateString()} ${when.toLocaleTimeString([], { hour: "2-digit", minute: "2-digit" })}` : ""}`,
    `${lengthText(f.settings?.rangeUm ?? 0)} · ${trim(rate)} lines/s · ${mode}${error}`,
  ];
  for (const text of lines) {
    const line = document.createElement("span");
    line.textContent = text;
    label.append(line);
  }
  if (f.warnings.length) {
    const warn = document.createElement("span");
    warn.className = "warning";
    warn.dataset.testid = "thumb-warnings";
    warn.textContent = `⚠ ${f.warnings.length} warning${f.warnings.length > 1 ? "s" : ""}`;
    warn.title = f.warnings.join("\n");
    label.append(warn);
  }
  return label;
}

/** Draws a frame's preview (the daemon's block averages, 8 bits) into `canvas`. */
async function loadThumb(id: string, canvas: HTMLCanvasElement): Promise<void> {
  try {
    const p = await scanner.getFramePreview({ id, maxSide: THUMB_SIDE });
    const ch = new Channel(p.pixels, p.lines);
    const step = p.pixels && p.maxUm > p.minUm ? (p.maxUm - p.minUm) / 255 : 0;
    for (let l = 0; l < p.lines; l++) {
      const row = Array.from(p.trace.subarray(l * p.pixels, (l + 1) * p.pixels), (v) => p.minUm + v * step);
      ch.setLine(l, row);
    }
    draw(canvas, ch);
  } catch (e) {
    // Left blank, and said where it would be seen: the gallery still lists the frame.
    canvas.title = `no preview: ${describe(e)}`;
  }
}

// ------------------------------------------------------------------ the status loop

let settingsForm: SettingsForm | null = null;
let fitPanel: FitPanel | null = null;
let scope: Scope | null = null;

function onEvent(ev: StatusEvent): void {
  const before = tab.status;
  tab.status = ev.status;
  renderStatus();
  const s = ev.status;
  if (scope) {
    scope.virtual = s?.device?.clock === ClockKind.VIRTUAL;
    scope.lineRateHz = settingsForm?.current?.lineRateHz ?? 0;
  }
  const job = s?.job;
  if (job && job.kind === JobKind.FRAME && jobRunning(s) && s?.state === ScannerState.SCANNING) void watchFrame(job.id);
  switch (ev.kind) {
    case EventKind.FRAME_COMPLETED:
      // The browser keeps a timing entry for every call (up to 250 a page), which the
      // page never reads: dropped, so a page left open keeps a flat heap.
      performance.clearResourceTimings();
      void refreshFrames();
      // What the preview quotes changed: a frame measured here, the noise of its prescan.
      void settingsForm?.showPreview();
      // A frame whose lines this page never followed (it ran between two events).
      if (!watching && view?.id !== ev.frameId) void showStoredFrame(ev.frameId);
      break;
    case EventKind.FIT_UPDATED:
      void fitPanel?.refresh(s?.fit, s?.deviceTimeS ?? 0);
      void settingsForm?.showPreview();
      break;
    case EventKind.SETTINGS_CHANGED:
      void settingsForm?.load();
      break;
    default:
      break;
  }
  if (ev.kind !== EventKind.FIT_UPDATED) fitPanel?.age(s?.fit, s?.deviceTimeS ?? 0);
  if (before?.state !== s?.state) scope?.phase(s?.state === ScannerState.PRESCANNING);
  view?.renderLines();
}

async function onConnected(): Promise<void> {
  tab.connected = true;
  setConnection("connected");
  if (tab.lease && !ownsLease()) saveLease(null);
  if (tab.lease) keepLease();
  await Promise.all([refreshWho(), settingsForm?.load(), refreshFrames(), fitPanel?.refresh(tab.status?.fit, tab.status?.deviceTimeS ?? 0)]);
  renderStatus();
  scope?.start();
  if (!view && !jobRunning(tab.status)) {
    const newest = $("frames-list").querySelector("li")?.dataset.frameId;
    if (newest) await showStoredFrame(newest);
  }
  document.body.dataset.ready = "true";
}

// A browser gives one host at most six HTTP/1.1 connections, and each gRPC-Web stream
// holds one: a hidden tab closes its streams (status, scope, frame) until it is shown
// again, so tabs in the background do not starve the one in front.
let statusAbort: AbortController | null = null;

const hidden = (): boolean => document.visibilityState === "hidden";

function untilShown(): Promise<void> {
  return new Promise((resolve) => {
    const check = (): void => {
      if (hidden()) return;
      document.removeEventListener("visibilitychange", check);
      resolve();
    };
    document.addEventListener("visibilitychange", check);
    check();
  });
}

/** Closes every stream of this tab (the lease, renewed by unary calls, is kept). */
function closeStreams(): void {
  tab.connected = false;
  watching?.abort.abort();
  watching = null;
  scope?.stop();
  renderControls();
}

async function statusLoop(): Promise<never> {
  let backoffMs = 250;
  document.addEventListener("visibilitychange", () => {
    if (hidden()) statusAbort?.abort();
  });
  for (;;) {
    if (hidden()) {
      closeStreams();
      setConnection("paused", "this tab is hidden: its streams are closed until it is shown");
      await untilShown();
    }
    const abort = new AbortController();
    statusAbort = abort;
    try {
      setConnection(tab.connected ? "connected" : "connecting");
      let first = true;
      for await (const ev of scanner.watchStatus({}, { signal: abort.signal })) {
        onEvent(ev);
        if (first) {
          first = false;
          backoffMs = 250;
          await onConnected();
        }
      }
      throw new Error("the status stream ended (postfitd stopped?)");
    } catch (e) {
      if (abort.signal.aborted && hidden()) continue;
      if (isUnauthenticated(e)) {
        tab.connected = false;
        setConnection("disconnected", describe(e));
        await askToken(token() ? "the token was refused: give another" : "this daemon needs a token");
        continue;
      }
      closeStreams();
      setConnection("disconnected", describe(e));
      await delay(backoffMs);
      backoffMs = Math.min(backoffMs * 2, 5000);
    }
  }
}

// ------------------------------------------------------------------ start

function start(): void {
  // The status stream first: its request is on its way while the panels are built
  // (synchronously, before any answer can be handled).
  void statusLoop();
  drawColourBar($("colour-bar") as HTMLCanvasElement);
  wireControls();
  wireToken();
  settingsForm = new SettingsForm($("settings-form") as HTMLFormElement, leaseId, (st) => {
    if (view && st) renderAxes(st.rangeUm ?? 0, st.offsetUm ?? 0, st.yOffsetUm ?? 0, view.pixels, view.lines);
    if (scope && st) scope.lineRateHz = st.lineRateHz ?? 0;
  });
  fitPanel = new FitPanel($("fit-plot"), $("fit-passes"));
  scope = new Scope($("scope"), $("scope-trigger") as HTMLInputElement);
  // For tests and lab scripts: what the page holds, read-only.
  (window as unknown as { postfitDashboard: unknown }).postfitDashboard = {
    frame: () =>
      view && {
        id: view.id,
        pixels: view.pixels,
        lines: view.lines,
        count: view.trace.count(),
        trace: Array.from(view.trace.heights),
        have: Array.from(view.trace.have),
      },
    latency: () => view && { arrivedMs: view.arrivedMs, paintedMs: view.paintedMs, timeOrigin: performance.timeOrigin },
    scope: () => scope?.drawn(),
  };
}

start();

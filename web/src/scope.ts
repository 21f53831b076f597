// The scope: reference, measured position and drive against device time, from
// WatchTelemetry, in a bounded ring buffer, and the error (reference − measured, nm)
// on its own axis while the sensor reads; the RMS tracking error of a running
// prescan. The rate asked for is fitted to the window: about one sample per plot
// pixel over the window's span of device time. While idle on the real-time clock
// the daemon still samples the held drive (20 a second). Triggered on the line
// start, the scope draws the last whole line (trace and retrace, from one left
// turnaround of the reference to the next) against the time in the line, so that a
// line stands still.
import uPlot from "uplot";
import { describe, scanner } from "./api";
import { delay, setText } from "./dom";
import { trim } from "./image";

/** Samples kept: the window. */
const CAPACITY = 1200;
/** Device seconds the window spans on the real-time clock. */
const WINDOW_S = 4;
/** On the virtual clock device time runs far faster than the wall clock: a low rate
 * keeps the page's load bounded. */
const VIRTUAL_RATE_HZ = 20;

export class Scope {
  private plot: uPlot;
  private t = new Float64Array(CAPACITY);
  private ref = new Float64Array(CAPACITY);
  private meas = new Float64Array(CAPACITY);
  private drive = new Float64Array(CAPACITY);
  private head = 0;
  private size = 0;
  private dirty = false;
  private abort: AbortController | null = null;
  private prescanning = false;
  private sq = 0;
  private n = 0;
  /** Whether the device runs on the virtual clock (set from the status). */
  virtual = false;
  /** Draw the last whole line from its start (the trigger), not the window. */
  private triggered = false;
  /** The line rate in force, lines/s. */
  private lineRate = 0;


  constructor(el: HTMLElement, trigger?: HTMLInputElement) {
    if (trigger) {
      this.triggered = trigger.checked;
      trigger.addEventListener("change", () => {
        this.triggered = trigger.checked;
        this.dirty = true;
        this.askAgain();
      });
    }
    const width = Math.max(320, Math.min(900, el.clientWidth || 720));
    this.plot = new uPlot(
      {
        width,
        height: 200,
        scales: { x: { time: false }, um: {}, v: {}, nm: {} },
        axes: [
          // Drawn with the plot, so it follows the trigger.
          { label: () => (this.triggered ? "time in the line, s (from its start)" : "device time, s") },
          { scale: "um", label: "x, µm" },
          { scale: "v", side: 1, label: "drive, V", grid: { show: false } },
          { scale: "nm", side: 1, label: "error, nm", grid: { show: false }, stroke: "#76b", size: 60 },
        ],
        // The reference is drawn last, dashed: on top of the others without hiding them.
        // The error first and light: the sensor's noise fills its axis while the
        // sensor reads, and the traces are drawn over it.
        series: [
          { label: "t" },
          { label: "error (ref − meas)", scale: "nm", stroke: "rgba(118, 102, 187, 0.45)", width: 1 },
          { label: "measured", scale: "um", stroke: "#2a7", width: 1 },
          { label: "drive", scale: "v", stroke: "#c44", width: 1 },
          { label: "reference", scale: "um", stroke: "#111", width: 1.5, dash: [6, 4] },
        ],
      },
      [[], [], [], [], []],
      el,
    );
    setInterval(() => this.redraw(), 100);
  }

  /** The line rate in force (from the settings), lines/s. */
  set lineRateHz(rate: number) {
    if (rate === this.lineRate) return;
    this.lineRate = rate;
    this.askAgain();
  }

  /** On the virtual clock the rate asked for follows the trigger and the line rate:
   * a running stream is asked again when either changes. */
  private askAgain(): void {
    if (this.virtual && this.abort) {
      this.stop();
      this.start();
    }
  }

  /** Whether a prescan runs (the tracking error is shown then). */
  phase(prescanning: boolean): void {
    if (prescanning && !this.prescanning) {
      this.sq = 0;
      this.n = 0;
    }
    this.prescanning = prescanning;
  }

  /** Follows WatchTelemetry until stopped, retrying after a failure. */
  start(): void {
    if (this.abort) return;
    const abort = new AbortController();
    this.abort = abort;
    void (async () => {
      while (!abort.signal.aborted) {
        // Triggered on the virtual clock, enough samples for a line to be seen (50 a
        // line, at most 400 a device second); else the window's rate.
        const rateHz = this.virtual
          ? this.triggered && this.lineRate > 0
            ? Math.min(400, Math.max(VIRTUAL_RATE_HZ, Math.round(50 * this.lineRate)))
            : VIRTUAL_RATE_HZ
          : Math.round(CAPACITY / WINDOW_S);
        setText("scope-rate", `${rateHz} samples/s of device time, last ${CAPACITY}`);
        try {
          for await (const b of scanner.watchTelemetry({ rateHz }, { signal: abort.signal })) {
            for (let i = 0; i < b.deviceTimeS.length; i++) {
              this.push(b.deviceTimeS[i], b.referenceUm[i], b.measuredUm[i], b.driveV[i]);
            }
          }
        } catch (e) {
          if (abort.signal.aborted) return;
          setText("scope-rate", `telemetry: ${describe(e)}`);
        }
        await delay(1000);
      }
    })();
  }

  stop(): void {
    this.abort?.abort();
    this.abort = null;
  }

  private push(t: number, ref: number, meas: number, drive: number): void {
    this.t[this.head] = t;
    this.ref[this.head] = ref;
    this.meas[this.head] = meas;
    this.drive[this.head] = drive;
    this.head = (this.head + 1) % CAPACITY;
    this.size = Math.min(CAPACITY, this.size + 1);
    this.dirty = true;
    if (this.prescanning && Number.isFinite(ref) && Number.isFinite(meas)) {
      this.sq += (ref - meas) ** 2;
      this.n += 1;
    }
  }

  /** What the plot holds now (for tests): x, reference, measured, drive, error. */
  drawn(): { x: number[]; reference: (number | null)[]; measured: (number | null)[]; drive: (number | null)[]; errorNm: (number | null)[] } {
    const [x, errorNm, measured, drive, reference] = this.plot.data as unknown as [number[], (number | null)[], (number | null)[], (number | null)[], (number | null)[]];
    return { x: [...x], reference: [...reference], measured: [...measured], drive: [...drive], errorNm: [...errorNm] };
  }

  /** The samples drawn, oldest first, as ring indices: the window, or with the
   * trigger the last whole line (between the last two left turnarounds of the
   * reference); `null` when the trigger finds no whole line. */
  private shown(): { from: number; count: number; t0: number } | null {
    const start = (this.head - this.size + CAPACITY) % CAPACITY;
    if (!this.triggered) return { from: start, count: this.size, t0: 0 };
    const at = (i: number) => this.ref[(start + i) % CAPACITY];
    // A line starts at a left turnaround: the reference stops falling and rises.
    const starts: number[] = [];
    for (let i = this.size - 2; i >= 1 && starts.length < 2; i--) {
      const [a, b, c] = [at(i - 1), at(i), at(i + 1)];
      if (Number.isFinite(a) && Number.isFinite(b) && Number.isFinite(c) && b <= a && b < c) starts.push(i);
    }
    if (starts.length < 2) return null;
    const [last, before] = starts;
    const from = (start + before) % CAPACITY;
    return { from, count: last - before + 1, t0: this.t[from] };
  }

  private redraw(): void {
    if (!this.dirty) return;
    this.dirty = false;
    const shown = this.shown();
    const count = shown?.count ?? 0;
    const from = shown?.from ?? 0;
    const pick = (a: Float64Array, f: (v: number, i: number) => number = (v) => v) => {
      const out = new Array<number | null>(count);
      for (let i = 0; i < count; i++) {
        const k = (from + i) % CAPACITY;
        const v = f(a[k], k);
        out[i] = Number.isFinite(v) ? v : null;
      }
      return out;
    };
    const t0 = shown?.t0 ?? 0;
    // reference − measured, as the daemon's tracking error and the line below.
    const errorNm = (m: number, k: number) => (this.ref[k] - m) * 1000;
    this.plot.setData([
      pick(this.t, (v) => v - t0) as number[],
      pick(this.meas, errorNm),
      pick(this.meas),
      pick(this.drive),
      pick(this.ref),
    ]);
    setText(
      "scope-trigger-state",
      this.triggered ? (shown ? `line of ${trim(count > 1 ? this.t[(from + count - 1) % CAPACITY] - t0 : 0)} s` : "waiting for a whole line") : "",
    );
    // The legend shows the newest sample unless the pointer is over the plot.
    if (count > 0 && this.plot.cursor.idx == null) this.plot.setLegend({ idx: count - 1 });
    setText(
      "tracking",
      this.n > 0 ? `tracking error (reference − measured) this prescan: ${trim(Math.sqrt(this.sq / this.n) * 1000)} nm RMS over ${this.n} samples` : "",
    );
  }
}

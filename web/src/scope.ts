// The scope: reference, measured position and drive against device time, from
// WatchTelemetry, in a bounded ring buffer; the tracking error (reference − measured)
// while the sensor is on (the prescan). The rate asked for is fitted to the window:
// about one sample per plot pixel over the window's span of device time.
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

  constructor(el: HTMLElement) {
    const width = Math.max(320, Math.min(900, el.clientWidth || 720));
    this.plot = new uPlot(
      {
        width,
        height: 200,
        scales: { x: { time: false }, um: {}, v: {} },
        axes: [
          { label: "device time, s" },
          { scale: "um", label: "x, µm" },
          { scale: "v", side: 1, label: "drive, V", grid: { show: false } },
        ],
        // The reference is drawn last, dashed: on top of the others without hiding them.
        series: [
          { label: "t" },
          { label: "measured", scale: "um", stroke: "#2a7", width: 1 },
          { label: "drive", scale: "v", stroke: "#c44", width: 1 },
          { label: "reference", scale: "um", stroke: "#111", width: 1.5, dash: [6, 4] },
        ],
      },
      [[], [], [], []],
      el,
    );
    setInterval(() => this.redraw(), 100);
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
        const rateHz = this.virtual ? VIRTUAL_RATE_HZ : Math.round(CAPACITY / WINDOW_S);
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

  private redraw(): void {
    if (!this.dirty) return;
    this.dirty = false;
    const start = (this.head - this.size + CAPACITY) % CAPACITY;
    const pick = (a: Float64Array) => {
      const out = new Array<number | null>(this.size);
      for (let i = 0; i < this.size; i++) {
        const v = a[(start + i) % CAPACITY];
        out[i] = Number.isFinite(v) ? v : null;
      }
      return out;
    };
    this.plot.setData([pick(this.t) as number[], pick(this.meas), pick(this.drive), pick(this.ref)]);
    // The legend shows the newest sample unless the pointer is over the plot.
    if (this.size > 0 && this.plot.cursor.idx == null) this.plot.setLegend({ idx: this.size - 1 });
    setText(
      "tracking",
      this.n > 0 ? `tracking error (reference − measured) this prescan: ${trim(Math.sqrt(this.sq / this.n) * 1000)} nm RMS over ${this.n} samples` : "",
    );
  }
}

// The fit panel: each direction's averaged prescan drive and its fitted polynomial
// (V against the phase u of a half line), the RMS residual of orders 2 to 5, the
// coefficients, the source and age of the fit, the drift since the previous fit, and
// how the refinement went (the error after each pass, the drive kept, why it stopped,
// whether the learning was carried from the last frame) with the correction it left.
import { timestampDate } from "@bufbuild/protobuf/wkt";
import uPlot from "uplot";
import { Code, ConnectError } from "@connectrpc/connect";
import { describe, scanner } from "./api";
import { $, setText } from "./dom";
import { trim } from "./image";
import { type Fit, FitSource, type Prescan, PrescanState, type Refinement, RefinementStop } from "./gen/postfit/v1/scanner_pb";

/** v(u) = Σ c_k u^k. */
function poly(c: number[], u: number): number {
  let v = 0;
  for (let k = c.length - 1; k >= 0; k--) v = v * u + c[k];
  return v;
}

/** A figure, compact: 102, 36, 8.2, 0.45. */
/** A voltage to three significant figures, in V from 1 V up and in mV below. */
export function volts(v: number): string {
  return Math.abs(v) >= 1 ? `${v.toPrecision(3)} V` : `${(v * 1000).toPrecision(3)} mV`;
}

function compact(v: number): string {
  const a = Math.abs(v);
  return a >= 10 ? v.toFixed(0) : a >= 1 ? v.toFixed(1) : v.toFixed(2);
}

const STOPS: Record<number, string> = {
  [RefinementStop.AT_NOISE_FLOOR]: "at the noise floor",
  [RefinementStop.CONVERGED]: "converged",
  [RefinementStop.MAX_ITERATIONS]: "iteration limit",
  [RefinementStop.CARRIED]: "carried correction held",
  [RefinementStop.FAILED]: "failed",
};

/** "102 → 36 → 18 → 8.2 nm (kept #3, converged; floor 2.5 nm)", and whether it was
 * carried or a carried correction was dropped. Drives are numbered from #0, the one
 * the refinement started from. */
export function refinementText(r: Refinement): string {
  const errors = r.errorsNm.length ? `${r.errorsNm.map(compact).join(" → ")} nm` : "no error measured";
  const kept = r.kept === undefined ? "kept the last correction" : `kept #${r.kept}`;
  const stop = STOPS[r.stop] ?? "stopped";
  let text = `refinement: ${errors} (${kept}, ${stop}; floor ${compact(r.noiseFloorNm)} nm)`;
  if (r.carried) text += ", carried from the last frame";
  if (r.carriedRejected) text += `; carried correction dropped: ${r.carriedRejected}`;
  return text;
}

export class FitPanel {
  private plot: uPlot;
  private passes: uPlot | null = null;
  private drift: number | undefined;

  constructor(el: HTMLElement, passesEl?: HTMLElement) {
    if (passesEl) {
      // The refinement's error after each pass (#0: the drive it started from), on a
      // log axis, with the noise floor the passes measure through.
      this.passes = new uPlot(
        {
          width: Math.max(320, Math.min(640, passesEl.clientWidth || 560)),
          height: 150,
          scales: { x: { time: false }, nm: { distr: 3 } },
          axes: [
            { label: "drive #", incrs: [1], values: (_u, ticks) => ticks.map((t) => `#${t}`) },
            { scale: "nm", label: "error, nm RMS" },
          ],
          series: [
            { label: "pass" },
            { label: "error", scale: "nm", stroke: "#3b6fb6", width: 2, points: { show: true, size: 7 } },
            { label: "noise floor", scale: "nm", stroke: "#888", width: 1, dash: [5, 4], points: { show: false } },
          ],
        },
        [[], [], []],
        passesEl,
      );
    }
    this.plot = new uPlot(
      {
        width: Math.max(320, Math.min(640, el.clientWidth || 560)),
        height: 220,
        // At order 5 the average and the fit lie on one another: what they differ by,
        // per direction, is on its own axis (mV, right).
        scales: { x: { time: false }, v: {}, mv: {} },
        axes: [
          { label: "phase u" },
          { scale: "v", label: "drive, V" },
          { scale: "mv", side: 1, label: "average − fit, mV", grid: { show: false } },
        ],
        // The residuals first, so that the drives are drawn over them.
        series: [
          { label: "u" },
          { label: "forward residual", scale: "mv", stroke: "#9dbbe3", width: 1 },
          { label: "backward residual", scale: "mv", stroke: "#f3c39b", width: 1 },
          { label: "forward avg", scale: "v", stroke: "#3b6fb6", width: 1 },
          { label: "forward fit", scale: "v", stroke: "#0b2c5e", width: 2, dash: [6, 3] },
          { label: "backward avg", scale: "v", stroke: "#d9822b", width: 1 },
          { label: "backward fit", scale: "v", stroke: "#7a3c00", width: 2, dash: [6, 3] },
        ],
      },
      [[], [], [], [], [], [], []],
      el,
    );
  }

  /** Shows the drift of the newest frame's fit against the one before, V RMS. */
  setDrift(v: number | undefined): void {
    this.drift = v;
  }

  /** Shows the refinement of the fit in force and the correction it left. */
  private refinement(fit: Fit | undefined): void {
    const el = $("fit-refinement");
    const r = fit?.refinement;
    el.dataset.iterations = String(r?.iterations ?? 0);
    el.dataset.carried = String(r?.carried ?? false);
    if (this.passes) {
      const errors = r?.errorsNm ?? [];
      const floor = r?.noiseFloorNm ?? 0;
      this.passes.setData([errors.map((_, i) => i), errors.map((e) => (e > 0 ? e : null)), errors.map(() => (floor > 0 ? floor : null))]);
      const holder = this.passes.root.parentElement as HTMLElement;
      holder.dataset.errors = errors.join(" ");
      // Shown when there is a pass to show.
      holder.hidden = errors.length === 0;
    }
    if (!fit) {
      el.textContent = "";
      return;
    }
    const correction = fit.correctionKnots
      ? `correction ${compact(fit.correctionRmsV * 1000)} mV RMS (${fit.correctionKnots} knots a half)`
      : "no correction beyond the polynomials";
    el.textContent = `${r ? refinementText(r) : "no refinement"}; ${correction}`;
  }

  /** Updates the age of the fit in force. */
  age(fit: Fit | undefined, nowDeviceS: number): void {
    this.refinement(fit);
    if (!fit) {
      setText("fit-summary", "no fit yet: run a prescan");
      return;
    }
    const source = fit.source === FitSource.OVERRIDE ? "override" : "prescan";
    // A fit restored at start was made on another device clock: its wall-clock time
    // is all that is known of its age.
    const made = fit.createdAt ? timestampDate(fit.createdAt) : undefined;
    const age = fit.restored
      ? `made ${made ? made.toLocaleString() : "in an earlier session"} (restored at start)`
      : `age ${trim(Math.max(0, nowDeviceS - fit.createdDeviceS))} s (device)`;
    const drift = this.drift === undefined ? "" : `, drift since previous fit ${volts(this.drift)} RMS`;
    setText(
      "fit-summary",
      `order ${fit.order}, ${source}${fit.locked ? ", locked" : ""}, ${fit.refinements} refinements, ${age}${drift}`,
    );
  }

  /** Reloads the prescan behind the fit in force and draws both. */
  async refresh(fit: Fit | undefined, nowDeviceS: number): Promise<void> {
    let prescan: Prescan | null = null;
    // NOT_FOUND is no fit or no prescan yet; anything else is said in the panel.
    const failures: string[] = [];
    const failed = (what: string, e: unknown) => {
      if (!(e instanceof ConnectError && e.code === Code.NotFound)) failures.push(`${what} could not be read: ${describe(e)}`);
    };
    try {
      if (!fit) fit = await scanner.getFit({});
    } catch (e) {
      failed("the fit", e);
      fit = undefined;
    }
    try {
      prescan = await scanner.getPrescan({ id: fit?.prescanId ?? "" });
      // The last prescan (asked for when the fit is an override) may be one that
      // failed: no fit was made from it, so it is not drawn against the fit.
      if (prescan.state === PrescanState.FAILED) prescan = null;
    } catch (e) {
      failed("its prescan", e);
      prescan = null;
    }
    this.age(fit, nowDeviceS);
    if (failures.length) setText("fit-summary", `${$("fit-summary").textContent}; ${failures.join("; ")}`);
    const u = prescan?.phaseU.length ? prescan.phaseU : Array.from({ length: 101 }, (_, i) => -1 + i / 50);
    const fwd = fit?.forward?.coefficients ?? [];
    const bwd = fit?.backward?.coefficients ?? [];
    const nan = () => u.map(() => null);
    const fitF = fwd.length ? u.map((x) => poly(fwd, x)) : nan();
    const fitB = bwd.length ? u.map((x) => poly(bwd, x)) : nan();
    this.plot.setData([
      [...u],
      residual(prescan?.forwardV, fitF),
      residual(prescan?.backwardV, fitB),
      prescan ? [...prescan.forwardV] : nan(),
      fitF,
      prescan ? [...prescan.backwardV] : nan(),
      fitB,
    ] as uPlot.AlignedData);
    const residuals = document.querySelector("#residuals tbody");
    residuals?.replaceChildren(
      ...(prescan?.residuals ?? []).map((r) => row(String(r.order), trim(r.forwardRmsV * 1000), trim(r.backwardRmsV * 1000))),
    );
    const coefficients = document.querySelector("#coefficients tbody");
    coefficients?.replaceChildren(
      ...fwd.map((c, k) => row(`c${k}`, c.toPrecision(6), (bwd[k] ?? NaN).toPrecision(6))),
    );
  }
}

/** Samples a residual is smoothed over: the prescan's average still carries the
 * controller's noise (hundreds of mV), and what the fit leaves is the slow part. */
const RESIDUAL_WINDOW_FRACTION = 1 / 50;

/** (average − fit) in mV, smoothed by a centred moving average of a fiftieth of the
 * half line; all null when there is no average to compare. */
function residual(avg: ArrayLike<number> | undefined, fitted: (number | null)[]): (number | null)[] {
  if (!avg || avg.length !== fitted.length || fitted.some((f) => f === null)) return fitted.map(() => null);
  const d = fitted.map((f, i) => (avg[i] - (f as number)) * 1000);
  const half = Math.max(0, Math.floor((d.length * RESIDUAL_WINDOW_FRACTION) / 2));
  const out: number[] = [];
  let sum = 0;
  let lo = 0;
  let hi = -1;
  for (let i = 0; i < d.length; i++) {
    const a = Math.max(0, i - half);
    const b = Math.min(d.length - 1, i + half);
    while (hi < b) sum += d[++hi];
    while (lo < a) sum -= d[lo++];
    out.push(sum / (hi - lo + 1));
  }
  return out;
}

function row(...cells: string[]): HTMLTableRowElement {
  const tr = document.createElement("tr");
  for (const c of cells) {
    const td = document.createElement("td");
    td.textContent = c;
    tr.append(td);
  }
  return tr;
}

// The fit panel: each direction's averaged prescan drive and its fitted polynomial
// (V against the phase u of a half line), the RMS residual of orders 2 to 5, the
// coefficients, the source and age of the fit, the drift since the previous fit, and
// how the refinement went (the error after each pass, the drive kept, why it stopped,
// whether the learning was carried from the last frame) with the correction it left.
import { timestampDate } from "@bufbuild/protobuf/wkt";
import uPlot from "uplot";
import { scanner } from "./api";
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
  private drift: number | undefined;

  constructor(el: HTMLElement) {
    this.plot = new uPlot(
      {
        width: Math.max(320, Math.min(640, el.clientWidth || 560)),
        height: 220,
        scales: { x: { time: false } },
        axes: [{ label: "phase u" }, { label: "drive, V" }],
        series: [
          { label: "u" },
          { label: "forward avg", stroke: "#3b6fb6", width: 1 },
          { label: "forward fit", stroke: "#0b2c5e", width: 2, dash: [6, 3] },
          { label: "backward avg", stroke: "#d9822b", width: 1 },
          { label: "backward fit", stroke: "#7a3c00", width: 2, dash: [6, 3] },
        ],
      },
      [[], [], [], [], []],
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
    try {
      if (!fit) fit = await scanner.getFit({});
    } catch {
      fit = undefined;
    }
    try {
      prescan = await scanner.getPrescan({ id: fit?.prescanId ?? "" });
      // The last prescan (asked for when the fit is an override) may be one that
      // failed: no fit was made from it, so it is not drawn against the fit.
      if (prescan.state === PrescanState.FAILED) prescan = null;
    } catch {
      prescan = null;
    }
    this.age(fit, nowDeviceS);
    const u = prescan?.phaseU.length ? prescan.phaseU : Array.from({ length: 101 }, (_, i) => -1 + i / 50);
    const fwd = fit?.forward?.coefficients ?? [];
    const bwd = fit?.backward?.coefficients ?? [];
    const nan = () => u.map(() => null);
    this.plot.setData([
      [...u],
      prescan ? [...prescan.forwardV] : nan(),
      fwd.length ? u.map((x) => poly(fwd, x)) : nan(),
      prescan ? [...prescan.backwardV] : nan(),
      bwd.length ? u.map((x) => poly(bwd, x)) : nan(),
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

function row(...cells: string[]): HTMLTableRowElement {
  const tr = document.createElement("tr");
  for (const c of cells) {
    const td = document.createElement("td");
    td.textContent = c;
    tr.append(td);
  }
  return tr;
}

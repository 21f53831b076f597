// The scan settings form: GetScanSettings fills it, Apply sends the changed fields in
// one UpdateScanSettings. An INVALID_ARGUMENT names its field (`settings.pixels = …`):
// the message is shown next to that field, and the daemon changed nothing. While the
// fields are edited, PreviewScanSettings says what the daemon expects of them (the
// prescan's gains, the learning's time, what the sensor's noise allows, the frames
// measured there), before Apply.
import { Code, ConnectError } from "@connectrpc/connect";
import { describe, scanner } from "./api";
import { DriveMode, FitOrderMode, RefitPolicy, type ExpectedFrame, type ScanSettings, type ScanSettingsPreview } from "./gen/postfit/v1/scanner_pb";
import { lengthText, trim } from "./image";

type Kind = "float" | "uint" | "bool" | "order-mode" | "refit" | "drive-mode";

/** The kinds shown as a select of the enum's values. */
const isEnum = (k: Kind): boolean => k === "order-mode" || k === "refit" || k === "drive-mode";

/** The form's fields, as ScanSettings names them (snake_case, the daemon's words). */
const FIELDS: ReadonlyArray<{ name: string; key: keyof ScanSettings; kind: Kind; label: string }> = [
  { name: "range_um", key: "rangeUm", kind: "float", label: "range, µm" },
  { name: "offset_um", key: "offsetUm", kind: "float", label: "x offset, µm" },
  { name: "y_offset_um", key: "yOffsetUm", kind: "float", label: "y offset, µm" },
  { name: "pixels", key: "pixels", kind: "uint", label: "pixels" },
  { name: "lines", key: "lines", kind: "uint", label: "lines" },
  { name: "line_rate_hz", key: "lineRateHz", kind: "float", label: "line rate, Hz" },
  { name: "prescan_cycles", key: "prescanCycles", kind: "uint", label: "prescan cycles" },
  { name: "fit_order", key: "fitOrder", kind: "uint", label: "fit order" },
  { name: "fit_order_mode", key: "fitOrderMode", kind: "order-mode", label: "order mode" },
  { name: "fit_continuous", key: "fitContinuous", kind: "bool", label: "continuous" },
  { name: "refine_iterations", key: "refineIterations", kind: "uint", label: "refine iterations" },
  { name: "refit_policy", key: "refitPolicy", kind: "refit", label: "refit policy" },
  { name: "refit_max_age_s", key: "refitMaxAgeS", kind: "float", label: "refit max age, s" },
  { name: "lead_in_cycles", key: "leadInCycles", kind: "uint", label: "lead-in cycles" },
  { name: "drive_mode", key: "driveMode", kind: "drive-mode", label: "drive mode" },
  { name: "monitor_sensor", key: "monitorSensor", kind: "bool", label: "monitor sensor" },
  { name: "monitor_max_error_pct", key: "monitorMaxErrorPct", kind: "float", label: "monitor max error, %" },
  { name: "track_drift", key: "trackDrift", kind: "bool", label: "track drift" },
];

const ENUMS: Record<string, [number, string][]> = {
  "order-mode": [
    [FitOrderMode.FIXED, "fixed"],
    [FitOrderMode.AUTO, "auto"],
  ],
  refit: [
    [RefitPolicy.BEFORE_EVERY_FRAME, "before every frame"],
    [RefitPolicy.NEVER, "never"],
    [RefitPolicy.IF_OLDER_THAN, "if older than"],
  ],
  "drive-mode": [
    [DriveMode.POSTFIT, "postfit"],
    [DriveMode.OPEN_LOOP, "open loop"],
    [DriveMode.CLOSED_LOOP, "closed loop"],
  ],
};

export class SettingsForm {
  /** The settings in force, as last read. */
  current: ScanSettings | null = null;
  private inputs = new Map<string, HTMLInputElement | HTMLSelectElement>();
  private errors = new Map<string, HTMLElement>();
  private submit: HTMLButtonElement;
  private note: HTMLElement;
  private preview: HTMLElement;
  /** Counts previews asked for: only the newest answer is shown. */
  private previews = 0;
  private previewTimer: ReturnType<typeof setTimeout> | undefined;

  constructor(
    form: HTMLFormElement,
    private leaseId: () => string,
    private changed: (s: ScanSettings | null) => void,
  ) {
    for (const f of FIELDS) {
      const label = document.createElement("label");
      label.textContent = f.label;
      let input: HTMLInputElement | HTMLSelectElement;
      if (isEnum(f.kind)) {
        const select = document.createElement("select");
        for (const [value, text] of ENUMS[f.kind]) select.add(new Option(text, String(value)));
        input = select;
      } else {
        const i = document.createElement("input");
        i.type = f.kind === "bool" ? "checkbox" : "text";
        if (f.kind !== "bool") i.inputMode = "decimal";
        input = i;
      }
      input.name = f.name;
      input.dataset.field = f.name;
      const error = document.createElement("span");
      error.className = "field-error";
      error.dataset.testid = `error-${f.name}`;
      error.setAttribute("role", "alert");
      label.append(input, error);
      form.append(label);
      // An edit answers the field's refusal: its message goes, and the field is no
      // longer marked as holding a value that is not in force.
      const edited = () => {
        error.textContent = "";
        input.classList.remove("refused");
        this.schedulePreview();
      };
      input.addEventListener("input", edited);
      if (input instanceof HTMLSelectElement || (input instanceof HTMLInputElement && input.type === "checkbox")) {
        input.addEventListener("change", edited);
      }
      this.inputs.set(f.name, input);
      this.errors.set(f.name, error);
    }
    this.submit = document.createElement("button");
    this.submit.type = "submit";
    this.submit.textContent = "Apply";
    this.submit.dataset.testid = "settings-apply";
    this.note = document.createElement("p");
    this.note.className = "form-note";
    this.note.dataset.testid = "settings-note";
    this.preview = document.createElement("div");
    this.preview.className = "preview";
    this.preview.dataset.testid = "settings-preview";
    form.append(this.submit, this.note, this.preview);
    form.addEventListener("submit", (ev) => {
      ev.preventDefault();
      void this.apply();
    });
  }

  /** Reads the settings in force into the form (clearing errors and edits). */
  async load(): Promise<void> {
    try {
      this.current = await scanner.getScanSettings({});
    } catch (e) {
      this.note.textContent = `the settings in force could not be read: ${describe(e)}`;
      return;
    }
    for (const f of FIELDS) {
      const input = this.inputs.get(f.name);
      const v = this.current[f.key];
      if (!input) continue;
      if (input instanceof HTMLInputElement && input.type === "checkbox") input.checked = !!v;
      else input.value = v === undefined ? "" : String(v);
    }
    for (const e of this.errors.values()) e.textContent = "";
    for (const i of this.inputs.values()) i.classList.remove("refused");
    this.changed(this.current);
    void this.showPreview();
  }

  /** The fields as a patch of the settings in force (only what differs), or the
   * first field that is not a value of its kind. */
  private patch(): { patch: Record<string, unknown> } | { field: string; message: string } {
    const patch: Record<string, unknown> = {};
    for (const f of FIELDS) {
      const input = this.inputs.get(f.name);
      if (!input) continue;
      const was = this.current?.[f.key];
      let value: unknown;
      if (input instanceof HTMLInputElement && input.type === "checkbox") value = input.checked;
      else if (isEnum(f.kind)) value = Number(input.value);
      else {
        const text = input.value.trim();
        const n = Number(text);
        if (text === "" || !Number.isFinite(n) || (f.kind === "uint" && (!Number.isInteger(n) || n < 0))) {
          return { field: f.name, message: f.kind === "uint" ? "a whole number ≥ 0" : "a number" };
        }
        value = n;
      }
      if (value !== was) patch[f.key] = value;
    }
    return { patch };
  }

  /** Sends the changed fields; a refusal is shown at its field. */
  async apply(): Promise<void> {
    // A preview on its way is for the fields before this submit: its answer is
    // dropped, so it cannot overwrite the submit's own at a field.
    clearTimeout(this.previewTimer);
    this.previews++;
    for (const e of this.errors.values()) e.textContent = "";
    this.note.textContent = "";
    const made = this.patch();
    if ("field" in made) {
      this.errors.get(made.field)!.textContent = made.message;
      this.note.textContent = "not sent: fix the marked field";
      return;
    }
    const patch = made.patch;
    if (Object.keys(patch).length === 0) {
      this.note.textContent = "nothing changed";
      return;
    }
    try {
      this.current = await scanner.updateScanSettings({ settings: patch as ScanSettings, leaseId: this.leaseId() });
      this.note.textContent = "applied";
      await this.load();
    } catch (e) {
      const field = e instanceof ConnectError && e.code === Code.InvalidArgument ? /settings\.([a-z_]+)/.exec(e.rawMessage)?.[1] : undefined;
      const at = field ? this.errors.get(field) : undefined;
      if (at && field) {
        // The refused value stays for the user to correct, marked, with what is in force.
        at.textContent = this.refusal((e as ConnectError).rawMessage, field);
        this.inputs.get(field)?.classList.add("refused");
        this.note.textContent = "refused: nothing was changed";
      } else this.note.textContent = `refused: ${describe(e)}`;
    }
  }

  /** What a field shows when the daemon refuses its value: why, and what is in force. */
  private refusal(message: string, field: string): string {
    const f = FIELDS.find((f) => f.name === field);
    const inForce = f ? this.current?.[f.key] : undefined;
    return `${message}${inForce === undefined ? "" : ` (in force: ${String(inForce)})`}`;
  }

  /** A preview a moment after the last keystroke (one call per pause, not per key). */
  private schedulePreview(): void {
    // An answer still on its way is for values no longer in the fields.
    this.previews++;
    clearTimeout(this.previewTimer);
    this.previewTimer = setTimeout(() => void this.showPreview(), 250);
  }

  /** Asks the daemon what it expects of the fields as they are, and shows it. */
  async showPreview(): Promise<void> {
    const asked = ++this.previews;
    const made = this.patch();
    if ("field" in made) {
      this.preview.dataset.state = "invalid";
      this.preview.replaceChildren(line(`no preview: ${made.field} is not ${made.message}`, "muted"));
      return;
    }
    let p: ScanSettingsPreview;
    try {
      p = await scanner.previewScanSettings({ settings: made.patch as ScanSettings });
    } catch (e) {
      if (asked !== this.previews) return;
      const message = e instanceof ConnectError ? e.rawMessage : describe(e);
      const field = e instanceof ConnectError && e.code === Code.InvalidArgument ? /settings\.([a-z_]+)/.exec(e.rawMessage)?.[1] : undefined;
      const at = field ? this.errors.get(field) : undefined;
      if (at && field) at.textContent = this.refusal(message, field);
      this.preview.dataset.state = "refused";
      this.preview.replaceChildren(line(`the daemon would refuse this: ${message}`, "warning"));
      return;
    }
    if (asked !== this.previews) return;
    this.preview.dataset.state = "shown";
    this.preview.replaceChildren(...previewLines(p));
  }
}

/** Three significant digits (gains span 10⁻⁵ to 10⁵). */
function sig(v: number): string {
  return Number(v.toPrecision(3)).toString();
}

/** A paragraph of the preview. */
function line(text: string, className = "", testid = ""): HTMLElement {
  const el = document.createElement("p");
  el.textContent = text;
  if (className) el.className = className;
  if (testid) el.dataset.testid = testid;
  return el;
}

/** "3 passes, 4.1 % (2.6 s), 5.9 nm RMS, 0.8 nm noise" for a frame measured. */
function expectedText(f: ExpectedFrame): string {
  if (f.error) return `${f.label}: failed: ${f.error}`;
  const parts = [`${f.refinements} pass${f.refinements === 1 ? "" : "es"}`, `${sig(f.overheadPct)} % of this frame (${sig(f.overheadS)} s of learning)`];
  if (f.rmsErrorNm !== undefined) parts.push(`${sig(f.rmsErrorNm)} nm RMS`);
  if (f.noiseRmsNm !== undefined) parts.push(`${sig(f.noiseRmsNm)} nm noise`);
  return `${f.label}: ${parts.join(", ")}`;
}

/** What the preview says, a line each, as a person reads it. */
function previewLines(p: ScanSettingsPreview): HTMLElement[] {
  const s = p.settings;
  const mode = s?.driveMode === DriveMode.OPEN_LOOP ? "open loop" : s?.driveMode === DriveMode.CLOSED_LOOP ? "closed loop" : "postfit";
  const out = [line(`Expected at ${trim(s?.lineRateHz ?? 0)} lines/s over ${lengthText(s?.rangeUm ?? 0)}, ${mode}:`, "preview-head")];
  const g = p.prescanGains;
  if (g && mode !== "open loop") {
    out.push(
      line(
        `prescan PID: kp ${sig(g.kpVPerUm)} V/µm, ki ${sig(g.kiVPerUmS)} V/(µm·s), kd ${sig(g.kdVSPerUm)} V·s/µm (${p.prescanGainsSource})`,
        "",
        "preview-gains",
      ),
    );
  }
  const leadIn = p.rateLeadInLines
    ? `${p.rateLeadInLines} lead-in line${p.rateLeadInLines === 1 ? "" : "s"} more to learn the drift's rate`
    : "";
  const overhead = `${p.overheadMinPct === p.overheadMaxPct ? sig(p.overheadMinPct) : `${sig(p.overheadMinPct)}–${sig(p.overheadMaxPct)}`} % of this frame's ${sig(p.imagingS)} s`;
  if (mode === "postfit" && p.refits) {
    const later = Math.max(1, p.refinementPassLines - 1);
    const passes =
      p.maxRefinements === 0
        ? "no refinement"
        : p.maxRefinements === 1
          ? `one refinement pass of ${p.refinementPassLines} lines`
          : `a refinement pass of ${p.refinementPassLines} lines and up to ${p.maxRefinements - 1} more of ${later}`;
    out.push(
      line(
        `learning before the image: a prescan of ${p.prescanLines} lines, ${passes}${leadIn ? `, ${leadIn}` : ""}: ${overhead} (the approach to the line start on top)`,
        "",
        "preview-overhead",
      ),
    );
  } else if (mode === "postfit" && leadIn) {
    out.push(line(`learning before the image: ${leadIn}: ${overhead}`, "", "preview-overhead"));
  }
  if (mode === "postfit" && p.driftRateCarriedForS !== undefined) {
    out.push(
      line(
        `drift rate: carried from this line's last frame, for ${sig(p.driftRateCarriedForS)} s more (after that a frame starts without one)`,
        "",
        "preview-drift-rate",
      ),
    );
  }
  if (mode === "postfit") {
    if (p.sensorNoiseNm !== undefined) {
      out.push(
        line(
          `sensor noise σ = ${sig(p.sensorNoiseNm)} nm (${p.sensorNoisePrescanId}): the prescan's check allows ${sig(p.trackingAllowedNm ?? 0)} nm; each refinement pass sees through ${sig(p.refinementNoiseFloorNm ?? 0)} nm of it`,
          "",
          "preview-noise",
        ),
      );
    }
  }
  if (p.measuredHere.length) {
    out.push(line("measured here:", "preview-head"));
    for (const f of p.measuredHere) out.push(line(expectedText(f), "", "preview-here"));
  }
  if (p.envelope.length) {
    out.push(line("the envelope map:", "preview-head"));
    for (const f of p.envelope) out.push(line(expectedText(f), "", "preview-envelope"));
    out.push(line(p.envelopeSource, "muted"));
  }
  for (const w of p.warnings) out.push(line(`⚠ ${w}`, "warning", "preview-warning"));
  return out;
}

// The scan settings form: GetScanSettings fills it, Apply sends the changed fields in
// one UpdateScanSettings. An INVALID_ARGUMENT names its field (`settings.pixels = …`):
// the message is shown next to that field, and the daemon changed nothing.
import { Code, ConnectError } from "@connectrpc/connect";
import { describe, scanner } from "./api";
import { DriveMode, FitOrderMode, RefitPolicy, type ScanSettings } from "./gen/postfit/v1/scanner_pb";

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
      input.addEventListener("input", () => {
        error.textContent = "";
        input.classList.remove("refused");
      });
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
    form.append(this.submit, this.note);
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
  }

  /** Sends the changed fields; a refusal is shown at its field. */
  async apply(): Promise<void> {
    for (const e of this.errors.values()) e.textContent = "";
    this.note.textContent = "";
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
          this.errors.get(f.name)!.textContent = f.kind === "uint" ? "a whole number ≥ 0" : "a number";
          this.note.textContent = "not sent: fix the marked field";
          return;
        }
        value = n;
      }
      if (value !== was) patch[f.key] = value;
    }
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
        const f = FIELDS.find((f) => f.name === field);
        const inForce = f ? this.current?.[f.key] : undefined;
        at.textContent = `${(e as ConnectError).rawMessage}${inForce === undefined ? "" : ` (in force: ${String(inForce)})`}`;
        this.inputs.get(field)?.classList.add("refused");
        this.note.textContent = "refused: nothing was changed";
      } else this.note.textContent = `refused: ${describe(e)}`;
    }
  }
}

// Frame images on canvas, as `postfitctl frames get --png` draws them: viridis from the
// lowest to the highest height, line 0 at the top, pixel 0 at the left, one canvas
// pixel per frame pixel (the page scales it with CSS, pixelated), a colour bar in nm,
// µm axes and a scale bar. An image whose heights are all the same is drawn in the
// map's middle colour, and its bar says `flat: 0.00 nm` instead of a range.

/** Viridis as postfitctl's plotters draws it: linear between these 8 colours. */
const VIRIDIS: ReadonlyArray<readonly [number, number, number]> = [
  [68, 1, 84],
  [70, 50, 127],
  [54, 92, 141],
  [39, 127, 143],
  [31, 162, 136],
  [74, 194, 110],
  [160, 219, 57],
  [254, 232, 37],
];

/** 256 entries of the map, RGB. */
export const LUT: Uint8ClampedArray = (() => {
  const lut = new Uint8ClampedArray(256 * 3);
  for (let i = 0; i < 256; i++) {
    const x = (i / 255) * (VIRIDIS.length - 1);
    const k = Math.min(VIRIDIS.length - 2, Math.floor(x));
    const f = x - k;
    for (let c = 0; c < 3; c++) {
      lut[i * 3 + c] = Math.round(VIRIDIS[k][c] + (VIRIDIS[k + 1][c] - VIRIDIS[k][c]) * f);
    }
  }
  return lut;
})();

/** A frame channel being filled line by line. */
export class Channel {
  readonly heights: Float64Array;
  readonly have: Uint8Array;
  min = Infinity;
  max = -Infinity;
  constructor(
    readonly pixels: number,
    readonly lines: number,
  ) {
    this.heights = new Float64Array(pixels * lines);
    this.have = new Uint8Array(lines);
  }

  /** Stores line `line`; returns whether the height range grew (a full redraw). */
  setLine(line: number, values: ArrayLike<number>): boolean {
    if (line >= this.lines || values.length !== this.pixels) return false;
    let grew = false;
    for (let i = 0; i < this.pixels; i++) {
      const v = values[i];
      this.heights[line * this.pixels + i] = v;
      if (Number.isFinite(v)) {
        if (v < this.min) ((this.min = v), (grew = true));
        if (v > this.max) ((this.max = v), (grew = true));
      }
    }
    this.have[line] = 1;
    return grew;
  }

  /** Lines held so far. */
  count(): number {
    let n = 0;
    for (const h of this.have) n += h;
    return n;
  }
}

/** Draws `channel` on `canvas` (sized to it): every held line, or only `rows`. */
export function draw(canvas: HTMLCanvasElement, channel: Channel, rows?: number[]): void {
  if (canvas.width !== channel.pixels || canvas.height !== channel.lines) {
    canvas.width = channel.pixels;
    canvas.height = channel.lines;
    rows = undefined;
  }
  const ctx = canvas.getContext("2d");
  if (!ctx) return;
  // A flat channel (one height) has no range: the map's middle colour.
  const flat = !(channel.max > channel.min);
  const span = flat ? 1 : channel.max - channel.min;
  const paint = (line: number, image: ImageData, y: number) => {
    for (let i = 0; i < channel.pixels; i++) {
      const v = channel.heights[line * channel.pixels + i];
      const o = (y * channel.pixels + i) * 4;
      if (!Number.isFinite(v)) {
        image.data[o + 3] = 0;
        continue;
      }
      const k = (flat ? MIDDLE : Math.max(0, Math.min(255, Math.round(((v - channel.min) / span) * 255)))) * 3;
      image.data[o] = LUT[k];
      image.data[o + 1] = LUT[k + 1];
      image.data[o + 2] = LUT[k + 2];
      image.data[o + 3] = 255;
    }
  };
  if (rows) {
    const image = ctx.createImageData(channel.pixels, 1);
    for (const line of rows) {
      paint(line, image, 0);
      ctx.putImageData(image, 0, line);
    }
    return;
  }
  const image = ctx.createImageData(channel.pixels, channel.lines);
  for (let line = 0; line < channel.lines; line++) {
    if (channel.have[line]) paint(line, image, line);
  }
  ctx.putImageData(image, 0, 0);
}

/** The map's entry a flat image (one height) is drawn in. */
export const MIDDLE = 128;

/** The colour bar: the map from bottom (lowest) to top (highest); for a flat image the
 * one colour it is drawn in. */
export function drawColourBar(canvas: HTMLCanvasElement, flat = false): void {
  const ctx = canvas.getContext("2d");
  if (!ctx) return;
  canvas.width = 1;
  canvas.height = 256;
  const image = ctx.createImageData(1, 256);
  for (let y = 0; y < 256; y++) {
    const k = (flat ? MIDDLE : 255 - y) * 3;
    image.data.set([LUT[k], LUT[k + 1], LUT[k + 2], 255], y * 4);
  }
  ctx.putImageData(image, 0, 0);
  canvas.dataset.flat = String(flat);
}

/** What the colour bar says for heights `min`..`max` (µm): the range in nm at its top
 * and bottom, or for an image whose heights are all the same, that it is flat and at
 * what height (`flat: 0.00 nm`), not a range that is not there. */
export function barLabels(min: number, max: number): { flat: boolean; top: string; bottom: string } {
  if (max > min) return { flat: false, top: trim(max * 1000), bottom: trim(min * 1000) };
  // + 0: a flat −0 reads 0.00.
  return { flat: true, top: `flat: ${(min * 1000 + 0).toFixed(2)} nm`, bottom: "" };
}

/** The scale factor that shows a `pixels` × `lines` frame about `target` CSS pixels
 * wide: an integer, so every frame pixel is the same block. */
export function cssScale(pixels: number, lines: number, target: number): number {
  return Math.max(1, Math.floor(target / Math.max(pixels, lines)));
}

/** The side, in CSS pixels, of the square a frame is shown in: the frame is square in
 * µm (x and y span the same range) whatever its pixels and lines, so a 128 × 4096
 * frame is not shown 32 times as tall as wide. A whole multiple of the larger count up
 * to `target`, at most 512 px (the canvas keeps one pixel per frame pixel). */
export function displaySide(pixels: number, lines: number, target: number): number {
  return Math.min(512, Math.max(pixels, lines) * cssScale(pixels, lines, target));
}

/** A "nice" length ≤ `max` (1, 2 or 5 times a power of ten). */
export function niceLength(max: number): number {
  if (!(max > 0)) return 0;
  const p = 10 ** Math.floor(Math.log10(max));
  for (const m of [5, 2, 1]) if (m * p <= max) return m * p;
  return p;
}

/** A length in µm as text (nm below 1 µm). */
export function lengthText(um: number): string {
  return um >= 1 ? `${trim(um)} µm` : `${trim(um * 1000)} nm`;
}

/** A number without trailing zeros, at most 3 decimals. */
export function trim(v: number): string {
  return Number(v.toFixed(3)).toString();
}

/** Ticks for an axis over [lo, hi]: the multiples of a nice step (1, 2 or 5 times a
 * power of ten) within it, at most `most` of them. */
export function niceTicks(lo: number, hi: number, most = 6): number[] {
  if (!(hi > lo) || !Number.isFinite(lo) || !Number.isFinite(hi)) return [];
  const raw = (hi - lo) / Math.max(1, most - 1);
  const p = 10 ** Math.floor(Math.log10(raw));
  const step = [1, 2, 5, 10].map((m) => m * p).find((s) => Math.floor(hi / s + 1e-9) - Math.ceil(lo / s - 1e-9) + 1 <= most) ?? 10 * p;
  const out: number[] = [];
  for (let k = Math.ceil(lo / step - 1e-9); k * step <= hi + step * 1e-9; k++) out.push(Number((k * step).toPrecision(12)));
  return out;
}

/** Fills `axis` with ticks over [lo, hi]: each a `.tick` at its value's share of the
 * axis, `data-value` its value; along x from the left, along y from the top
 * (`from_top`), or from the bottom. The axis's `data-ticks` lists the values. */
export function renderTicks(axis: HTMLElement, lo: number, hi: number, along: "x" | "from-top" | "from-bottom", label: (v: number) => string = trim, most = 6): void {
  const ticks = niceTicks(lo, hi, most);
  const items = ticks.map((v) => {
    const el = document.createElement("span");
    el.className = "tick";
    el.dataset.value = String(v);
    const share = `${(((v - lo) / (hi - lo)) * 100).toFixed(3)}%`;
    if (along === "x") el.style.left = share;
    else if (along === "from-top") el.style.top = share;
    else el.style.bottom = share;
    el.textContent = label(v);
    return el;
  });
  axis.replaceChildren(...items);
  axis.dataset.ticks = ticks.join(" ");
}

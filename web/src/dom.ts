// Small DOM helpers: elements by id or data-testid, text, and a timer promise.

/** The element with id `id`, else the one with data-testid `id`. */
export function $(id: string): HTMLElement {
  const el = document.getElementById(id) ?? document.querySelector<HTMLElement>(`[data-testid="${id}"]`);
  if (!el) throw new Error(`the page has no element ${id}`);
  return el;
}

/** Sets the text of element `id`. */
export function setText(id: string, text: string): void {
  $(id).textContent = text;
}

/** Resolves after `ms` (for the reconnect backoff). */
export function delay(ms: number): Promise<void> {
  return new Promise((resolve) => setTimeout(resolve, ms));
}

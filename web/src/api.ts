// The one client of the page: gRPC-Web to the origin that served it (postfitd serves
// the page on its gRPC port, so no CORS is involved), with this tab's bearer token.
// The token lives in sessionStorage only: never in the URL, never logged.
import { Code, ConnectError, createClient, type Interceptor } from "@connectrpc/connect";
import { createGrpcWebTransport } from "@connectrpc/connect-web";
import { Role, ScannerService } from "./gen/postfit/v1/scanner_pb";

const TOKEN_KEY = "postfit.token";

/** This tab's token, if one was given. */
export function token(): string | null {
  return sessionStorage.getItem(TOKEN_KEY);
}

/** Keeps `value` as this tab's token (empty: forget it). */
export function setToken(value: string): void {
  if (value) sessionStorage.setItem(TOKEN_KEY, value);
  else sessionStorage.removeItem(TOKEN_KEY);
}

/** The authorization header of this tab, when it has a token. */
export function authHeaders(): Record<string, string> {
  const t = token();
  return t ? { authorization: `Bearer ${t}` } : {};
}

const auth: Interceptor = (next) => async (req) => {
  const t = token();
  if (t) req.header.set("authorization", `Bearer ${t}`);
  return await next(req);
};

const transport = createGrpcWebTransport({
  baseUrl: location.origin,
  interceptors: [auth],
});

/** The ScannerService client. */
export const scanner = createClient(ScannerService, transport);

/** A client whose calls outlive the page (fetch's keepalive): what a tab says as it
 * closes, such as giving its lease back. */
export const lastWords = createClient(
  ScannerService,
  createGrpcWebTransport({
    baseUrl: location.origin,
    interceptors: [auth],
    fetch: (input, init) => fetch(input, { ...init, keepalive: true }),
  }),
);

/** A call's error as the page shows it: the gRPC code's name and the message. */
export function describe(e: unknown): string {
  if (e instanceof ConnectError) return `${codeName(e.code)}: ${e.rawMessage}`;
  return String(e);
}

/** The gRPC code name, as grpcurl prints it (PERMISSION_DENIED). */
export function codeName(code: Code): string {
  return (Code[code] ?? "UNKNOWN").replace(/([a-z])([A-Z])/g, "$1_$2").toUpperCase();
}

/** Whether `e` is a refusal for want of a (good) token. */
export function isUnauthenticated(e: unknown): boolean {
  return e instanceof ConnectError && e.code === Code.Unauthenticated;
}

/** Who this tab is to the daemon (GetIdentity). */
export interface WhoAmI {
  auth: boolean;
  name: string;
  role: "observer" | "operator" | "admin";
}

const ROLES: Record<number, WhoAmI["role"]> = {
  [Role.OBSERVER]: "observer",
  [Role.OPERATOR]: "operator",
  [Role.ADMIN]: "admin",
};

/** Asks the daemon who this tab's token is; `null` when it is refused. */
export async function whoAmI(): Promise<WhoAmI | null> {
  try {
    const id = await scanner.getIdentity({});
    const role = ROLES[id.role];
    if (!role) throw new Error(`GetIdentity: a role this page does not know (${id.role})`);
    return { auth: id.auth, name: id.name, role };
  } catch (e) {
    if (e instanceof ConnectError && (e.code === Code.Unauthenticated || e.code === Code.PermissionDenied)) return null;
    throw e;
  }
}

//! The lab dashboard: a web page served at `/` on the gRPC port, beside gRPC and
//! gRPC-Web, so the page and the API share one origin and need no CORS.
//!
//! The page (`web/`, built by esbuild into `web/dist/`) is embedded in the binary with
//! `include_bytes!`: nothing is read from disk to serve it and nothing needs installing
//! beside `postfitd`. The page talks to the daemon only through the public gRPC-Web API.
//! One HTTP route sits beside it, under the same bearer-token auth as the API:
//! `GET /frames/<id>/<file>`, a stored frame's GSF or JSON file, as a download. The id
//! is validated as GetFrame validates it (not a frame id, or no such frame: 404), and
//! the file must be one the frame's metadata lists, by a name the store makes, a
//! regular file (not a link) that reads back undamaged. (Who the caller is, the page
//! asks the API: GetIdentity.)
//!
//! This is a tower layer in front of the gRPC services: a GET or HEAD for one of these
//! paths is answered here; everything else (every gRPC call is a POST) goes on.

use std::future::Future;
use std::pin::Pin;
use std::sync::{Arc, LazyLock};
use std::task::{Context, Poll};

use bytes::Bytes;
use http::{HeaderValue, Method, Request, Response, StatusCode, header};
use http_body_util::Full;
use sha2::{Digest, Sha256};

use super::auth::Auth;
use super::connections::{ConnectionHandle, Reservation};
use crate::device::{DeviceHandle, FrameMeta};

/// The method whose role a download needs: what reading a frame needs.
const READ_FRAME_PATH: &str = "/postfit.v1.ScannerService/GetFrame";

/// One embedded file of the page.
struct Asset {
    /// Its content type.
    content_type: &'static str,
    /// Its bytes, from `web/dist/`.
    bytes: &'static [u8],
}

/// The page: `index.html` and what it loads.
const INDEX: Asset = Asset {
    content_type: "text/html; charset=utf-8",
    bytes: include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/web/dist/index.html")),
};
/// The bundled script.
const APP_JS: Asset = Asset {
    content_type: "text/javascript; charset=utf-8",
    bytes: include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/web/dist/app.js")),
};
/// The bundled style sheet.
const APP_CSS: Asset = Asset {
    content_type: "text/css; charset=utf-8",
    bytes: include_bytes!(concat!(env!("CARGO_MANIFEST_DIR"), "/web/dist/app.css")),
};
/// The licences of the third-party code in the bundle (made by the build from the
/// packages' own files).
const LICENSES: Asset = Asset {
    content_type: "text/plain; charset=utf-8",
    bytes: include_bytes!(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/web/dist/licenses.txt"
    )),
};

/// The content security policy of every answer: the page loads only its own assets
/// and talks only to its own origin (gRPC-Web and the routes above).
const CSP: &str = "default-src 'self'; img-src 'self' data: blob:; connect-src 'self'; \
                   style-src 'self'; script-src 'self'; frame-ancestors 'none'; base-uri 'none'";

/// One ETag for all assets: they change together, with the binary.
static ETAG: LazyLock<HeaderValue> = LazyLock::new(|| {
    let mut hash = Sha256::new();
    for asset in [&INDEX, &APP_JS, &APP_CSS, &LICENSES] {
        hash.update(asset.bytes);
    }
    let digest = hash.finalize();
    let hex: String = digest[..8].iter().map(|b| format!("{b:02x}")).collect();
    HeaderValue::from_str(&format!("\"{hex}\"")).unwrap_or(HeaderValue::from_static("\"0\""))
});

/// What a GET path asks for.
#[derive(Debug, Clone, PartialEq, Eq)]
enum Route {
    /// An embedded asset.
    Asset(&'static str),
    /// A file of a stored frame: its id and the file name.
    FrameFile { id: String, file: String },
}

impl Route {
    /// The route of `path`, or `None` for a path the dashboard does not serve.
    fn parse(path: &str) -> Option<Route> {
        match path {
            "/" | "/index.html" => Some(Route::Asset("index.html")),
            "/app.js" => Some(Route::Asset("app.js")),
            "/app.css" => Some(Route::Asset("app.css")),
            "/licenses.txt" => Some(Route::Asset("licenses.txt")),
            _ => {
                let rest = path.strip_prefix("/frames/")?;
                let (id, file) = rest.split_once('/')?;
                Some(Route::FrameFile {
                    id: id.to_owned(),
                    file: file.to_owned(),
                })
            }
        }
    }
}

/// What the dashboard needs to answer.
struct Dashboard {
    auth: Arc<Auth>,
    device: DeviceHandle,
}

/// The tower layer that serves the dashboard in front of the gRPC services.
#[derive(Clone)]
pub struct DashboardLayer {
    dashboard: Option<Arc<Dashboard>>,
}

impl std::fmt::Debug for DashboardLayer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DashboardLayer")
            .field("enabled", &self.dashboard.is_some())
            .finish()
    }
}

impl DashboardLayer {
    /// The dashboard over `device` with `auth` for its routes; with `enabled` false
    /// every request goes on to the gRPC services untouched.
    pub fn new(enabled: bool, auth: Arc<Auth>, device: DeviceHandle) -> Self {
        Self {
            dashboard: enabled.then(|| Arc::new(Dashboard { auth, device })),
        }
    }
}

impl<S> tower::Layer<S> for DashboardLayer {
    type Service = DashboardService<S>;

    fn layer(&self, inner: S) -> Self::Service {
        DashboardService {
            inner,
            dashboard: self.dashboard.clone(),
        }
    }
}

/// The service of [`DashboardLayer`].
#[derive(Clone)]
pub struct DashboardService<S> {
    inner: S,
    dashboard: Option<Arc<Dashboard>>,
}

impl<S> std::fmt::Debug for DashboardService<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DashboardService")
            .field("enabled", &self.dashboard.is_some())
            .finish()
    }
}

/// The future of [`DashboardService`].
type ServiceFuture<E> =
    Pin<Box<dyn Future<Output = Result<Response<tonic::body::Body>, E>> + Send + 'static>>;

impl<S, B, R> tower::Service<Request<B>> for DashboardService<S>
where
    S: tower::Service<Request<B>, Response = Response<R>>,
    S::Future: Send + 'static,
    S::Error: Send + 'static,
    R: http_body::Body<Data = Bytes> + Send + 'static,
    R::Error: Into<tonic::codegen::StdError>,
{
    type Response = Response<tonic::body::Body>;
    type Error = S::Error;
    type Future = ServiceFuture<S::Error>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: Request<B>) -> Self::Future {
        let route = (request.method() == Method::GET || request.method() == Method::HEAD)
            .then(|| Route::parse(request.uri().path()))
            .flatten();
        if let (Some(dashboard), Some(route)) = (&self.dashboard, route) {
            let dashboard = dashboard.clone();
            let head = request.method() == Method::HEAD;
            let headers = request.headers().clone();
            let connection = request.extensions().get::<ConnectionHandle>().cloned();
            return Box::pin(async move {
                let mut response = dashboard.answer(route, &headers, connection).await;
                if head {
                    *response.body_mut() = tonic::body::Body::empty();
                }
                Ok(response)
            });
        }
        let future = self.inner.call(request);
        Box::pin(async move {
            future
                .await
                .map(|response| response.map(tonic::body::Body::new))
        })
    }
}

/// An answer with `body`, its content type and the security headers.
fn respond(status: StatusCode, content_type: &str, body: Bytes) -> Response<tonic::body::Body> {
    respond_with(
        status,
        content_type,
        tonic::body::Body::new(Full::<Bytes>::new(body)),
    )
}

/// [`respond`] with a body of any kind (a download's stream).
fn respond_with(
    status: StatusCode,
    content_type: &str,
    body: tonic::body::Body,
) -> Response<tonic::body::Body> {
    let mut response = Response::new(body);
    *response.status_mut() = status;
    let headers = response.headers_mut();
    if let Ok(value) = HeaderValue::from_str(content_type) {
        headers.insert(header::CONTENT_TYPE, value);
    }
    headers.insert(
        header::X_CONTENT_TYPE_OPTIONS,
        HeaderValue::from_static("nosniff"),
    );
    headers.insert(
        header::CONTENT_SECURITY_POLICY,
        HeaderValue::from_static(CSP),
    );
    headers.insert(
        header::REFERRER_POLICY,
        HeaderValue::from_static("no-referrer"),
    );
    response
}

/// A plain-text error answer.
fn error(status: StatusCode, message: &str) -> Response<tonic::body::Body> {
    let mut response = respond(
        status,
        "text/plain; charset=utf-8",
        Bytes::from(format!("{message}\n")),
    );
    response
        .headers_mut()
        .insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
    response
}

impl Dashboard {
    async fn answer(
        &self,
        route: Route,
        headers: &http::HeaderMap,
        connection: Option<ConnectionHandle>,
    ) -> Response<tonic::body::Body> {
        match route {
            Route::Asset(name) => asset(name, headers),
            Route::FrameFile { id, file } => self.frame_file(headers, connection, id, file).await,
        }
    }

    /// The caller, or the error answer the API would give (as HTTP).
    fn caller(
        &self,
        headers: &http::HeaderMap,
    ) -> Result<super::auth::Caller, Response<tonic::body::Body>> {
        let authorization = headers.get(header::AUTHORIZATION).map(|v| v.as_bytes());
        self.auth
            .check(READ_FRAME_PATH, authorization)
            .map_err(|status| {
                let code = match status.code() {
                    tonic::Code::Unauthenticated => StatusCode::UNAUTHORIZED,
                    _ => StatusCode::FORBIDDEN,
                };
                error(code, status.message())
            })
    }

    async fn frame_file(
        &self,
        headers: &http::HeaderMap,
        connection: Option<ConnectionHandle>,
        id: String,
        file: String,
    ) -> Response<tonic::body::Body> {
        if let Err(response) = self.caller(headers) {
            return response;
        }
        let store = self.device.store().clone();
        let read = tokio::task::spawn_blocking(move || {
            read_frame_file(&store, connection.as_ref(), &id, &file)
        })
        .await;
        match read {
            Ok(Ok(download)) => {
                let content_type = if download.name.ends_with(".json") {
                    "application/json"
                } else {
                    "application/octet-stream"
                };
                let mut response = respond_with(StatusCode::OK, content_type, download.body);
                let headers = response.headers_mut();
                headers.insert(header::CONTENT_LENGTH, HeaderValue::from(download.len));
                // The name is one the store makes (checked by the store): plain
                // ASCII, no quotes.
                if let Ok(value) =
                    HeaderValue::from_str(&format!("attachment; filename=\"{}\"", download.name))
                {
                    headers.insert(header::CONTENT_DISPOSITION, value);
                }
                headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-store"));
                if let Some(reservation) = download.reservation {
                    response.extensions_mut().insert(reservation);
                }
                response
            }
            Ok(Err(FileError::Status(status, message))) => error(status, &message),
            Ok(Err(FileError::Busy(message))) => {
                let mut response = error(StatusCode::SERVICE_UNAVAILABLE, &message);
                response
                    .headers_mut()
                    .insert(header::RETRY_AFTER, HeaderValue::from_static("1"));
                response
            }
            Err(e) => error(StatusCode::INTERNAL_SERVER_ERROR, &e.to_string()),
        }
    }
}

/// An embedded asset, or 304 when the browser has it.
fn asset(name: &str, headers: &http::HeaderMap) -> Response<tonic::body::Body> {
    let asset = match name {
        "app.js" => &APP_JS,
        "app.css" => &APP_CSS,
        "licenses.txt" => &LICENSES,
        _ => &INDEX,
    };
    let etag = ETAG.clone();
    let fresh = headers
        .get(header::IF_NONE_MATCH)
        .is_some_and(|tag| tag.as_bytes() == etag.as_bytes());
    let mut response = if fresh {
        respond(StatusCode::NOT_MODIFIED, asset.content_type, Bytes::new())
    } else {
        respond(
            StatusCode::OK,
            asset.content_type,
            Bytes::from_static(asset.bytes),
        )
    };
    let headers = response.headers_mut();
    headers.insert(header::ETAG, etag);
    // Revalidated on every load: a new postfitd serves its own page at once.
    headers.insert(header::CACHE_CONTROL, HeaderValue::from_static("no-cache"));
    response
}

/// Why a frame file cannot be served.
enum FileError {
    /// The HTTP status and the message.
    Status(StatusCode, String),
    /// The budget for answers not yet read is spent (503 with `Retry-After`).
    Busy(String),
}

/// Bytes a download reads from its file at a time.
const DOWNLOAD_CHUNK: usize = 64 * 1024;

/// What one download holds in memory, at most, while its client does not read: the
/// chunk being read and HTTP's send buffer. A download reserves this from the budgets
/// (or its file's length, if less), whatever the file's size.
pub const DOWNLOAD_HELD_BYTES: u64 = DOWNLOAD_CHUNK as u64 + super::connections::SEND_BUFFER_BYTES;

/// What the check of a download's file holds while it reads the file: a 64 KiB
/// chunk, the header and what follows it in the same read, and the pixels carried
/// over (postfit-gsf's `check_gsf`; a JSON file's 64 KiB reader buffer). A small file
/// reserves this much, for its check.
const CHECK_HELD_BYTES: u64 = 3 * 64 * 1024;

/// A frame file checked for a download: its body streams it from the file, with its
/// share of the answers' budget.
struct Download {
    name: String,
    len: u64,
    body: tonic::body::Body,
    reservation: Option<Arc<Reservation>>,
}

/// Opens file `file` of frame `id` for a download (blocking I/O). The id is validated
/// as GetFrame validates it; the file must be one the metadata lists and a name the
/// store itself makes (so no path leaves the frame's directory, whatever the metadata
/// says), a regular file (not a link), and it is checked whole as GetFrame reads it
/// before a byte is sent: a damaged file is refused with GetFrame's message, never
/// served. It is then streamed from the file a chunk at a time, so one download holds
/// at most [`DOWNLOAD_HELD_BYTES`], reserved from the connection's and the daemon's
/// budgets before the file is read.
fn read_frame_file(
    store: &crate::acquisition::FrameStore,
    connection: Option<&ConnectionHandle>,
    id: &str,
    file: &str,
) -> Result<Download, FileError> {
    // A store error as GetFrame answers it: DATA_LOSS is 500 with the same message.
    let failed = |e: crate::acquisition::StoreError| {
        let status = tonic::Status::from(e);
        FileError::Status(
            StatusCode::INTERNAL_SERVER_ERROR,
            status.message().to_owned(),
        )
    };
    for (field, value) in [("frame id", id), ("file", file)] {
        crate::api::error::id_arg(field, value)
            .map_err(|e| FileError::Status(StatusCode::BAD_REQUEST, e.message().to_owned()))?;
    }
    let value = store
        .get(id)
        .map_err(failed)?
        .ok_or_else(|| FileError::Status(StatusCode::NOT_FOUND, format!("no frame {id}")))?;
    let meta: FrameMeta = serde_json::from_value(value).map_err(|e| {
        FileError::Status(
            StatusCode::INTERNAL_SERVER_ERROR,
            format!("frame {id}: unreadable metadata: {e}"),
        )
    })?;
    let listed = meta.files.iter().any(|path| {
        std::path::Path::new(path.as_str())
            .file_name()
            .is_some_and(|name| name == file)
    });
    let no_file = || {
        FileError::Status(
            StatusCode::NOT_FOUND,
            format!("frame {id} has no file {}", crate::api::error::quoted(file)),
        )
    };
    if !listed {
        return Err(no_file());
    }
    let opened = store.open_frame_file(id, file).map_err(failed)?;
    let Some(opened) = opened else {
        return Err(no_file());
    };
    let reservation = connection
        .map(|c| c.reserve(opened.len().clamp(CHECK_HELD_BYTES, DOWNLOAD_HELD_BYTES)))
        .transpose()
        .map_err(|status| FileError::Busy(status.message().to_owned()))?;
    let checked = opened.checked().map_err(failed)?;
    let len = checked.len();
    // Read a chunk at a time, the file opened for each (no descriptor held while the
    // client does not read), as long as it was when checked: a file replaced or
    // shortened since ends the body early, and the Content-Length tells the client.
    let chunks = futures_util::stream::unfold(Some((checked, 0u64)), |state| async move {
        let (checked, offset) = state?;
        if offset >= checked.len() {
            return None;
        }
        let read = tokio::task::spawn_blocking(move || {
            let chunk = checked.read_at(offset, DOWNLOAD_CHUNK);
            (checked, chunk)
        })
        .await;
        match read {
            Ok((checked, Ok(chunk))) => {
                let next = offset + chunk.len() as u64;
                let frame = http_body::Frame::data(Bytes::from(chunk));
                Some((Ok(frame), Some((checked, next))))
            }
            Ok((_, Err(e))) => {
                tracing::warn!(error = %e, "a download stopped");
                Some((Err(std::io::Error::other(e.to_string())), None))
            }
            Err(e) => Some((Err(std::io::Error::other(e.to_string())), None)),
        }
    });
    Ok(Download {
        name: file.to_owned(),
        len,
        body: tonic::body::Body::new(http_body_util::StreamBody::new(chunks)),
        reservation,
    })
}

/// The URL of the dashboard served at `addr`, for the log line at start.
pub fn url(addr: std::net::SocketAddr, tls: bool) -> String {
    let scheme = if tls { "https" } else { "http" };
    format!("{scheme}://{addr}/")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_route_to_assets_downloads_or_nothing() {
        assert_eq!(Route::parse("/"), Some(Route::Asset("index.html")));
        assert_eq!(Route::parse("/app.js"), Some(Route::Asset("app.js")));
        assert_eq!(
            Route::parse("/licenses.txt"),
            Some(Route::Asset("licenses.txt"))
        );
        assert_eq!(Route::parse("/dashboard/whoami"), None);
        assert_eq!(
            Route::parse("/frames/frame-000001/frame-000001-trace.gsf"),
            Some(Route::FrameFile {
                id: "frame-000001".into(),
                file: "frame-000001-trace.gsf".into()
            })
        );
        assert_eq!(Route::parse("/postfit.v1.ScannerService/GetStatus"), None);
        assert_eq!(Route::parse("/frames/frame-000001"), None);
    }

    #[test]
    fn the_embedded_page_loads_its_script_and_style() {
        let page = std::str::from_utf8(INDEX.bytes).expect("utf-8 page");
        assert!(
            page.contains("app.js") && page.contains("app.css"),
            "{page}"
        );
        assert!(!APP_JS.bytes.is_empty() && !APP_CSS.bytes.is_empty());
    }

    #[test]
    fn the_url_names_the_scheme_and_port() {
        let addr: std::net::SocketAddr = "127.0.0.1:50051".parse().unwrap();
        assert_eq!(url(addr, false), "http://127.0.0.1:50051/");
        assert_eq!(url(addr, true), "https://127.0.0.1:50051/");
    }
}

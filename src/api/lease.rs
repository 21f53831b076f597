//! The control lease (README, Security): one client at a time may command the scanner
//! while it holds an expiring lease; with no lease held, anyone may. Renewing without
//! a duration renews for the lease's own. Expiry runs on tokio's clock, so tests can
//! pause time.

use std::sync::Mutex;
use std::time::{Duration, SystemTime};

use tokio::sync::watch;
use tokio::time::Instant;
use tonic::Status;

/// Longest lease holder name, characters.
pub const MAX_HOLDER_CHARS: usize = 64;

/// A lease as granted.
#[derive(Debug, Clone, PartialEq)]
pub struct LeaseInfo {
    /// The id to pass as `lease_id`.
    pub id: String,
    /// Who holds it.
    pub holder: String,
    /// When it expires (wall clock).
    pub expires_at: SystemTime,
}

/// Who holds control, as every client is shown it.
#[derive(Debug, Clone, PartialEq)]
pub struct Control {
    /// The holder's name.
    pub holder: String,
    /// When the lease expires unless renewed (wall clock).
    pub expires_at: SystemTime,
}

impl LeaseInfo {
    fn control(&self) -> Control {
        Control {
            holder: self.holder.clone(),
            expires_at: self.expires_at,
        }
    }
}

/// The lease in force, if any.
#[derive(Debug)]
struct Held {
    info: LeaseInfo,
    expires: Instant,
    /// Its own duration: as acquired, or as last renewed with a duration given.
    ttl: Duration,
}

/// The lease registry.
#[derive(Debug)]
pub struct Leases {
    /// The lease in force (expired ones are cleared when looked at).
    held: Mutex<Option<Held>>,
    /// Duration of a lease when the client asks for none.
    default: Duration,
    /// Longest lease granted.
    max: Duration,
    /// Who holds it and until when, for whoever follows the status: sent on every
    /// change (acquired, renewed, released, freed, expired as seen by
    /// [`Leases::current`]).
    holders: watch::Sender<Option<Control>>,
}

impl Leases {
    /// A registry granting `default` leases, at most `max`.
    pub fn new(default: Duration, max: Duration) -> Self {
        Self {
            held: Mutex::new(None),
            default,
            max,
            holders: watch::Sender::new(None),
        }
    }

    fn duration(&self, seconds: f64) -> Result<Duration, Status> {
        if seconds == 0.0 {
            return Ok(self.default);
        }
        if !(seconds.is_finite() && seconds > 0.0 && seconds <= self.max.as_secs_f64()) {
            return Err(Status::invalid_argument(format!(
                "duration_s = {seconds}: give 0 for the default ({} s) or a number of seconds in (0, {}]",
                self.default.as_secs_f64(),
                self.max.as_secs_f64()
            )));
        }
        Ok(Duration::from_secs_f64(seconds))
    }

    fn current(&self) -> std::sync::MutexGuard<'_, Option<Held>> {
        let mut held = self.held.lock().unwrap_or_else(|e| e.into_inner());
        if held.as_ref().is_some_and(|h| h.expires <= Instant::now()) {
            *held = None;
            self.tell(None);
        }
        held
    }

    /// Tells the followers who holds the lease now (only when that changed).
    fn tell(&self, holder: Option<Control>) {
        self.holders.send_if_modified(|h| {
            let changed = *h != holder;
            *h = holder;
            changed
        });
    }

    /// Follows who holds the lease: the receiver sees each change. An expiry is seen
    /// once something looks at the lease; [`Leases::expires`] says when to look.
    pub fn follow(&self) -> watch::Receiver<Option<Control>> {
        self.holders.subscribe()
    }

    /// When the lease in force expires, if one is held.
    pub fn expires(&self) -> Option<Instant> {
        self.current().as_ref().map(|h| h.expires)
    }

    /// Grants the lease to `holder`.
    ///
    /// # Errors
    /// FAILED_PRECONDITION naming the holder while someone else holds it;
    /// INVALID_ARGUMENT for a bad holder or duration.
    pub fn acquire(&self, holder: &str, seconds: f64) -> Result<LeaseInfo, Status> {
        let holder = holder.trim();
        if holder.is_empty() || holder.chars().count() > MAX_HOLDER_CHARS {
            return Err(Status::invalid_argument(format!(
                "holder: give who you are (1 to {MAX_HOLDER_CHARS} characters; this is {})",
                holder.chars().count()
            )));
        }
        // It is logged and shown to every client: a newline or an escape sequence
        // would forge a log line or repaint an operator's terminal, and an invisible
        // or bidirectional formatting character would hide or reverse the name.
        if let Some(which) = super::text::first_invisible(holder) {
            return Err(Status::invalid_argument(format!(
                "holder: holds {which}, which does not show as itself; give a name"
            )));
        }
        let duration = self.duration(seconds)?;
        let mut held = self.current();
        if let Some(h) = held.as_ref() {
            return Err(Status::failed_precondition(format!(
                "control is held by {} until it is released or expires; wait or ask them",
                h.info.holder
            )));
        }
        let info = LeaseInfo {
            id: format!("lease-{:032x}", rand::random::<u128>()),
            holder: holder.to_string(),
            expires_at: SystemTime::now() + duration,
        };
        *held = Some(Held {
            info: info.clone(),
            expires: Instant::now() + duration,
            ttl: duration,
        });
        self.tell(Some(info.control()));
        Ok(info)
    }

    /// Extends the lease `id`: it expires `seconds` from now, or with `seconds` = 0
    /// its own duration from now (the one it was acquired with, or last renewed
    /// with), so renewing never shortens a lease unless a shorter duration is asked
    /// for; a duration given becomes the lease's own.
    ///
    /// # Errors
    /// NOT_FOUND when `id` is not the lease in force (expired or released);
    /// INVALID_ARGUMENT for a bad duration.
    pub fn renew(&self, id: &str, seconds: f64) -> Result<LeaseInfo, Status> {
        let asked = (seconds != 0.0)
            .then(|| self.duration(seconds))
            .transpose()?;
        let mut held = self.current();
        match held.as_mut() {
            Some(h) if h.info.id == id => {
                let duration = asked.unwrap_or(h.ttl);
                h.ttl = duration;
                h.expires = Instant::now() + duration;
                h.info.expires_at = SystemTime::now() + duration;
                self.tell(Some(h.info.control()));
                Ok(h.info.clone())
            }
            _ => Err(Status::not_found(format!(
                "no lease {id} in force (expired or released); acquire a new one"
            ))),
        }
    }

    /// Gives the lease `id` back.
    ///
    /// # Errors
    /// NOT_FOUND when `id` is not the lease in force.
    pub fn release(&self, id: &str) -> Result<(), Status> {
        let mut held = self.current();
        match held.as_ref() {
            Some(h) if h.info.id == id => {
                *held = None;
                self.tell(None);
                Ok(())
            }
            _ => Err(Status::not_found(format!(
                "no lease {id} in force (expired or released)"
            ))),
        }
    }

    /// Frees the lease in force, whoever holds it (an admin's override); returns who
    /// held it.
    pub fn force_release(&self) -> Option<String> {
        let freed = self.current().take().map(|h| h.info.holder);
        self.tell(None);
        freed
    }

    /// Whether a mutating call carrying `lease_id` may proceed.
    ///
    /// # Errors
    /// FAILED_PRECONDITION naming the holder when someone holds the lease and
    /// `lease_id` is not theirs.
    pub fn check(&self, lease_id: &str) -> Result<(), Status> {
        // A lease id is the daemon's own: one no lease could have is refused even
        // when no lease is held.
        super::error::id_arg("lease_id", lease_id)?;
        match self.current().as_ref() {
            Some(h) if h.info.id != lease_id => Err(Status::failed_precondition(format!(
                "control is held by {}; pass its lease_id, or wait until it is released or expires",
                h.info.holder
            ))),
            _ => Ok(()),
        }
    }

    /// Who holds the lease now, and until when.
    pub fn control(&self) -> Option<Control> {
        self.current().as_ref().map(|h| h.info.control())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn holder(l: &Leases) -> Option<String> {
        l.control().map(|c| c.holder)
    }

    fn leases() -> Leases {
        Leases::new(Duration::from_secs(10), Duration::from_secs(3600))
    }

    #[tokio::test(start_paused = true)]
    async fn a_lease_expires_after_its_default_10_s_unless_renewed() {
        let l = leases();
        let a = l.acquire("alice", 0.0).unwrap();
        assert!(
            l.acquire("bob", 0.0)
                .unwrap_err()
                .message()
                .contains("alice")
        );
        assert!(l.check("").is_err());
        assert!(l.check(&a.id).is_ok());
        tokio::time::advance(Duration::from_millis(9_999)).await;
        assert_eq!(holder(&l).as_deref(), Some("alice"));
        // Renewed at 9.999 s for another 10 s: held at 19.998 s, free at 19.999 s.
        l.renew(&a.id, 0.0).unwrap();
        tokio::time::advance(Duration::from_millis(9_999)).await;
        assert_eq!(holder(&l).as_deref(), Some("alice"));
        tokio::time::advance(Duration::from_millis(1)).await;
        assert_eq!(holder(&l), None);
        assert!(l.check("").is_ok(), "anyone may command once it expired");
        assert_eq!(
            l.renew(&a.id, 0.0).unwrap_err().code(),
            tonic::Code::NotFound
        );
        let b = l.acquire("bob", 2.5).unwrap();
        assert_ne!(a.id, b.id);
        tokio::time::advance(Duration::from_millis(2_500)).await;
        assert_eq!(holder(&l), None);
    }

    #[tokio::test(start_paused = true)]
    async fn renewing_without_a_duration_keeps_the_leases_own() {
        let l = leases();
        let a = l.acquire("alice", 60.0).unwrap();
        tokio::time::advance(Duration::from_secs(1)).await;
        // 59 s were left: renewed for its own 60 s, not the default 10 s.
        l.renew(&a.id, 0.0).unwrap();
        tokio::time::advance(Duration::from_millis(59_999)).await;
        assert_eq!(holder(&l).as_deref(), Some("alice"));
        // A duration asked for is granted, shorter too, and becomes its own.
        l.renew(&a.id, 2.0).unwrap();
        tokio::time::advance(Duration::from_millis(1_500)).await;
        l.renew(&a.id, 0.0).unwrap();
        tokio::time::advance(Duration::from_millis(1_999)).await;
        assert_eq!(holder(&l).as_deref(), Some("alice"));
        tokio::time::advance(Duration::from_millis(1)).await;
        assert_eq!(holder(&l), None);
        assert_eq!(
            l.renew(&a.id, -1.0).unwrap_err().code(),
            tonic::Code::InvalidArgument
        );
    }

    #[tokio::test(start_paused = true)]
    async fn a_follower_sees_every_change_of_holder_and_expiry() {
        let l = leases();
        let mut seen = l.follow();
        assert_eq!(*seen.borrow_and_update(), None);
        let told = |seen: &mut watch::Receiver<Option<Control>>| {
            seen.borrow_and_update().as_ref().map(|c| c.holder.clone())
        };
        let a = l.acquire("alice", 5.0).unwrap();
        assert!(seen.has_changed().unwrap());
        assert_eq!(
            *seen.borrow_and_update(),
            Some(Control {
                holder: "alice".into(),
                expires_at: a.expires_at
            })
        );
        // A renewal moves the expiry: told too.
        let renewed = l.renew(&a.id, 60.0).unwrap();
        assert!(seen.has_changed().unwrap());
        assert_eq!(
            seen.borrow_and_update().as_ref().map(|c| c.expires_at),
            Some(renewed.expires_at)
        );
        assert!(renewed.expires_at > a.expires_at);
        l.release(&a.id).unwrap();
        assert_eq!(*seen.borrow_and_update(), None);
        l.acquire("bob", 5.0).unwrap();
        assert_eq!(told(&mut seen).as_deref(), Some("bob"));
        assert_eq!(l.force_release().as_deref(), Some("bob"));
        assert_eq!(*seen.borrow_and_update(), None);
        // An expiry: told when the lease is looked at, at or after `expires`.
        l.acquire("carol", 2.0).unwrap();
        assert_eq!(told(&mut seen).as_deref(), Some("carol"));
        let at = l.expires().unwrap();
        tokio::time::sleep_until(at).await;
        assert!(!seen.has_changed().unwrap(), "not looked at yet");
        assert_eq!(l.expires(), None);
        assert!(seen.has_changed().unwrap());
        assert_eq!(*seen.borrow_and_update(), None);
    }

    #[tokio::test(start_paused = true)]
    async fn release_and_forced_release_free_it() {
        let l = leases();
        let a = l.acquire("alice", 60.0).unwrap();
        assert_eq!(
            l.release("lease-x").unwrap_err().code(),
            tonic::Code::NotFound
        );
        l.release(&a.id).unwrap();
        assert_eq!(holder(&l), None);
        l.acquire("carol", 3600.0).unwrap();
        assert_eq!(l.force_release().as_deref(), Some("carol"));
        assert_eq!(l.force_release(), None);
        for bad in [f64::NAN, -1.0, 3600.5, f64::INFINITY] {
            assert_eq!(
                l.acquire("dave", bad).unwrap_err().code(),
                tonic::Code::InvalidArgument,
                "{bad}"
            );
        }
        assert_eq!(
            l.acquire("  ", 1.0).unwrap_err().code(),
            tonic::Code::InvalidArgument
        );
    }

    #[tokio::test(start_paused = true)]
    async fn a_holder_with_control_characters_or_too_long_is_refused() {
        let l = leases();
        for bad in [
            "m\nFAKE line \u{1b}[2J",
            "tab\there",
            &"x".repeat(65),
            "ok\u{202e}live",
            "\u{200b}",
            "a\u{2066}b",
            "x\u{0600}",
            "x\u{1D173}",
            "x\u{E0069}",
            "x\u{2028}y",
            "x\u{2029}y",
            "\u{3164}",
            "\u{115F}",
            "\u{2800}",
            "x\u{034F}",
            "x\u{FE0F}",
            "a\u{3000}b",
        ] {
            let e = l.acquire(bad, 1.0).unwrap_err();
            assert_eq!(e.code(), tonic::Code::InvalidArgument, "{bad:?}");
            assert!(!e.message().contains(bad), "echoed: {}", e.message());
        }
        assert_eq!(holder(&l), None);
        l.acquire(&"é".repeat(64), 1.0).unwrap();
    }
}

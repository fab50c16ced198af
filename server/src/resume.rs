//! Sessions that outlive their connection (docs/PROTOCOL.md §11).
//!
//! Every session with a resumable id is in the [`Registry`]: either *attached* to the
//! connection task that runs it (which holds a take-over token), or *parked* after its
//! connection dropped, waiting for a resume until its grace timer expires. A parked session
//! keeps its inference-worker session: the worker goes on generating frames from the audio it
//! has, up to the session's output budget, so nothing is lost while the client reconnects.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, PoisonError};
use std::time::Duration;

use tokio_util::sync::CancellationToken;

enum Entry<T> {
    /// Run by a connection; cancelling the token asks it to park the session.
    Attached(CancellationToken),
    /// Waiting for a resume until the deadline; the number tells the grace timer which
    /// parking it belongs to.
    Parked(Box<T>, u64, tokio::time::Instant),
}

/// What [`Registry::take`] found.
pub enum Take<T> {
    /// The parked session, now owned by the caller (and attached to nothing), and the end
    /// of its grace period (a failed resume parks it again until then:
    /// [`Registry::park_until`]).
    Parked(Box<T>, tokio::time::Instant),
    /// Still attached to a connection, which has been asked to hand it over: retry shortly.
    Attached,
    /// No such session (unknown, expired, finished or abandoned).
    Unknown,
}

/// Resumable sessions by id.
pub struct Registry<T> {
    inner: Arc<Mutex<Inner<T>>>,
}

struct Inner<T> {
    entries: HashMap<String, Entry<T>>,
    parkings: u64,
}

impl<T> Default for Registry<T> {
    fn default() -> Self {
        Registry {
            inner: Arc::new(Mutex::new(Inner {
                entries: HashMap::new(),
                parkings: 0,
            })),
        }
    }
}

impl<T: Send + 'static> Registry<T> {
    fn lock(&self) -> std::sync::MutexGuard<'_, Inner<T>> {
        // The map stays consistent under every operation; a panic elsewhere cannot break it.
        self.inner.lock().unwrap_or_else(PoisonError::into_inner)
    }

    /// Records that a connection runs session `id`; `takeover` is cancelled when a resume
    /// for `id` arrives on another connection.
    pub fn attach(&self, id: &str, takeover: CancellationToken) {
        self.lock()
            .entries
            .insert(id.to_owned(), Entry::Attached(takeover));
    }

    /// Parks `session` under `id` for `grace`; it is dropped (and its worker session closed)
    /// if no [`Self::take`] claims it by then. Needs a tokio runtime.
    pub fn park(&self, id: &str, session: T, grace: Duration) {
        self.park_until(id, session, tokio::time::Instant::now() + grace);
    }

    /// Parks `session` under `id` until `deadline` (the grace period runs from the
    /// disconnect, whatever resumes fail in between).
    pub fn park_until(&self, id: &str, session: T, deadline: tokio::time::Instant) {
        let parking = {
            let mut inner = self.lock();
            inner.parkings += 1;
            let n = inner.parkings;
            inner
                .entries
                .insert(id.to_owned(), Entry::Parked(Box::new(session), n, deadline));
            n
        };
        let inner = self.inner.clone();
        let id = id.to_owned();
        tokio::spawn(async move {
            tokio::time::sleep_until(deadline).await;
            let expired = {
                let mut inner = inner.lock().unwrap_or_else(PoisonError::into_inner);
                match inner.entries.get(&id) {
                    Some(Entry::Parked(_, n, _)) if *n == parking => inner.entries.remove(&id),
                    _ => None,
                }
            };
            if expired.is_some() {
                tracing::info!(session = %id, "resume grace expired: session dropped");
            }
            drop(expired);
        });
    }

    /// Claims session `id` for a resume.
    pub fn take(&self, id: &str) -> Take<T> {
        let mut inner = self.lock();
        match inner.entries.get(id) {
            None => Take::Unknown,
            Some(Entry::Attached(token)) => {
                token.cancel();
                Take::Attached
            }
            Some(Entry::Parked(..)) => match inner.entries.remove(id) {
                Some(Entry::Parked(session, _, deadline)) => Take::Parked(session, deadline),
                _ => Take::Unknown,
            },
        }
    }

    /// Forgets `id` (the session finished, failed or was abandoned). A parked session with
    /// that id is dropped.
    pub fn remove(&self, id: &str) {
        let removed = self.lock().entries.remove(id);
        drop(removed);
    }

    /// Drops every parked session (shutdown: none can be resumed any more).
    pub fn clear_parked(&self) {
        let parked: Vec<Entry<T>> = {
            let mut inner = self.lock();
            let ids: Vec<String> = inner
                .entries
                .iter()
                .filter(|(_, e)| matches!(e, Entry::Parked(..)))
                .map(|(k, _)| k.clone())
                .collect();
            ids.iter()
                .filter_map(|id| inner.entries.remove(id))
                .collect()
        };
        drop(parked);
    }

    /// Sessions parked now.
    pub fn parked(&self) -> usize {
        self.lock()
            .entries
            .values()
            .filter(|e| matches!(e, Entry::Parked(..)))
            .count()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Taken and parked again until its deadline (a failed resume), a session still expires
    /// when the first grace period ends.
    #[tokio::test(start_paused = true)]
    async fn a_failed_resume_does_not_extend_the_grace_period() {
        let r: Registry<u32> = Registry::default();
        r.park("a", 1, Duration::from_secs(10));
        for _ in 0..3 {
            tokio::time::sleep(Duration::from_secs(3)).await;
            let Take::Parked(v, deadline) = r.take("a") else {
                panic!("parked")
            };
            r.park_until("a", *v, deadline);
        }
        tokio::time::sleep(Duration::from_millis(1500)).await;
        tokio::task::yield_now().await;
        assert!(
            matches!(r.take("a"), Take::Unknown),
            "expired 10 s after the first parking"
        );
    }

    #[tokio::test(start_paused = true)]
    async fn parked_sessions_are_taken_once_or_expire() {
        let r: Registry<u32> = Registry::default();
        r.park("a", 1, Duration::from_secs(5));
        assert!(matches!(r.take("a"), Take::Parked(v, _) if *v == 1));
        assert!(matches!(r.take("a"), Take::Unknown));
        r.park("b", 2, Duration::from_secs(5));
        tokio::time::sleep(Duration::from_secs(6)).await;
        tokio::task::yield_now().await;
        assert!(matches!(r.take("b"), Take::Unknown));
        assert_eq!(r.parked(), 0);
    }

    #[tokio::test(start_paused = true)]
    async fn an_old_timer_does_not_expire_a_later_parking() {
        let r: Registry<u32> = Registry::default();
        r.park("a", 1, Duration::from_secs(5));
        tokio::time::sleep(Duration::from_secs(4)).await;
        assert!(matches!(r.take("a"), Take::Parked(..)));
        r.park("a", 2, Duration::from_secs(5));
        tokio::time::sleep(Duration::from_secs(2)).await; // the first timer fires here
        tokio::task::yield_now().await;
        assert!(matches!(r.take("a"), Take::Parked(v, _) if *v == 2));
    }

    #[tokio::test]
    async fn taking_an_attached_session_asks_its_connection_to_hand_it_over() {
        let r: Registry<u32> = Registry::default();
        let token = CancellationToken::new();
        r.attach("a", token.clone());
        assert!(matches!(r.take("a"), Take::Attached));
        assert!(token.is_cancelled());
        r.remove("a");
        assert!(matches!(r.take("a"), Take::Unknown));
    }
}

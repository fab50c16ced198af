//! The body of one inference worker thread: it applies its sessions' [`Command`]s, feeds their
//! audio within the output budget ([`super::flow`]), steps every live session that received
//! audio in one batch, then runs clip sessions ([`Pace::Clip`]) until the next round is due.

use std::collections::{HashMap, HashSet};
use std::time::{Duration, Instant};

use mambatalk_model::ModelError;
use mambatalk_model::stream::session::{Frame, StreamModel, StreamSession, advance_sessions};
use tokio::sync::mpsc;
use tracing::{debug, warn};

use super::flow::{FEED_PER_ROUND, SAMPLES_PER_FRAME, Slot};
use super::{Command, Event, Pace};
use crate::metrics as m;

/// A worker's sessions, by session key.
type Slots<'m> = HashMap<u64, Slot<'m>>;

/// Frames a clip session advances per network call: rows enough for the products to run at
/// matrix-product speed, few enough that a call takes a few milliseconds, and no more than
/// the few-row kernel takes, so that every row is computed exactly as a live session's frame
/// is (the clip's frames equal the websocket's bit for bit). With live sessions on the worker
/// a call is 16 frames (about 3.6 ms for the default model on one core of the reference
/// machine, the most a live round waits for it); alone, 32 (5.4 ms, and 25 % less time per
/// frame).
fn clip_frames(live: bool) -> usize {
    let most = if live { 16 } else { 32 };
    match mambatalk_model::nn::few_row_kernel_rows() {
        0 => most,
        rows => rows.min(most),
    }
}

/// The body of one worker thread.
pub(super) fn worker_loop(
    model: &StreamModel,
    mut rx: mpsc::Receiver<Command>,
    index: usize,
    batch_window: Duration,
) {
    let mut slots: Slots<'_> = HashMap::new();
    let mut dirty: HashSet<u64> = HashSet::new();
    let mut last_round = Instant::now();
    debug!(worker = index, "inference worker started");
    loop {
        // Block for commands only when no session can make progress by itself.
        let first = if slots.values().any(Slot::runnable) {
            match rx.try_recv() {
                Ok(cmd) => Some(cmd),
                Err(mpsc::error::TryRecvError::Empty) => None,
                Err(mpsc::error::TryRecvError::Disconnected) => break,
            }
        } else {
            match rx.blocking_recv() {
                Some(cmd) => Some(cmd),
                None => break,
            }
        };
        if let Some(cmd) = first {
            gather(
                model,
                &mut rx,
                &mut slots,
                &mut dirty,
                cmd,
                last_round,
                batch_window,
            );
        }
        last_round = Instant::now();
        slots.retain(|_, s| !s.shared.closed.load(std::sync::atomic::Ordering::Acquire));
        round(model, &mut slots, &mut dirty, last_round + batch_window);
    }
    debug!(worker = index, "inference worker stopped");
}

/// Applies `first` and every command that arrives until the batch window closes.
///
/// With several sessions, rounds start at most every `batch_window`: input that arrives sooner
/// waits for the rest of the window, so that one batched step serves many sessions (a lone
/// session costs almost as much per step as dozens batched). Under load a step outlasts the
/// window and the next round starts at once with everything that arrived meanwhile.
fn gather<'m>(
    model: &'m StreamModel,
    rx: &mut mpsc::Receiver<Command>,
    slots: &mut Slots<'m>,
    dirty: &mut HashSet<u64>,
    first: Command,
    last_round: Instant,
    batch_window: Duration,
) {
    let now = Instant::now();
    let window_end = if slots.len() > 1 {
        (last_round + batch_window).max(now)
    } else {
        now
    };
    handle(model, slots, dirty, first);
    loop {
        while let Ok(cmd) = rx.try_recv() {
            handle(model, slots, dirty, cmd);
        }
        let now = Instant::now();
        if now >= window_end {
            break;
        }
        std::thread::sleep((window_end - now).min(Duration::from_micros(500)));
    }
}

/// One round: feed, one batched step of the live sessions, the clips until `clips_until` (the
/// earliest the next round may start) but at least one call, then the final frames of the
/// sessions that ended.
fn round<'m>(
    model: &'m StreamModel,
    slots: &mut Slots<'m>,
    dirty: &mut HashSet<u64>,
    clips_until: Instant,
) {
    // Feed each live session as much audio as its output budget allows, at most a few frames'
    // worth per round: frames leave after every round, so a client that sends a whole
    // utterance at once gets its first frames after one round, not after all of them.
    let mut failed = Vec::new();
    for (id, slot) in slots.iter_mut().filter(|(_, s)| s.pace == Pace::Live) {
        let budget = slot
            .room()
            .saturating_mul(SAMPLES_PER_FRAME)
            .max(if slot.room() > 0 { 1 } else { 0 })
            .min(FEED_PER_ROUND);
        match slot.feed(budget) {
            Ok(true) => {
                dirty.insert(*id);
            }
            Ok(false) => {}
            Err(e) => {
                slot.fail(e);
                failed.push(*id);
            }
        }
    }
    for id in failed {
        slots.remove(&id);
        dirty.remove(&id);
    }
    advance(model, slots, dirty);
    clips(slots, clips_until);
    finish_ended(slots);
}

/// Advances the clip sessions, [`clip_frames`] frames of one session per call, taking the
/// sessions in turn (each fed just ahead of what it computes), until `until` — but at least
/// one call per round, so clips progress under any live load while a round grows by one
/// call at most. Live sessions come first: clips fill the time until the next live round.
fn clips(slots: &mut Slots<'_>, until: Instant) {
    let mut ids: Vec<u64> = slots
        .iter()
        .filter(|(_, s)| s.pace == Pace::Clip)
        .map(|(id, _)| *id)
        .collect();
    if ids.is_empty() {
        return;
    }
    ids.sort_unstable();
    let per_call = clip_frames(ids.len() < slots.len());
    let mut calls = 0usize;
    loop {
        let mut progressed = false;
        for id in &ids {
            if calls > 0 && Instant::now() >= until {
                return;
            }
            let Some(slot) = slots.get_mut(id) else {
                continue;
            };
            let frames = per_call.min(slot.room());
            if frames == 0 {
                continue;
            }
            let pending = slot.session.pending_frames();
            let fed = if pending < frames {
                slot.feed((frames - pending) * SAMPLES_PER_FRAME + SAMPLES_PER_FRAME)
            } else {
                Ok(false)
            };
            // (The step histograms describe the live batches; a job's time is in
            // `mambatalk_generate_seconds`.)
            let step = fed.and_then(|fed| {
                let out = slot
                    .session
                    .advance_frames(frames)
                    .map_err(|e| e.to_string())?;
                Ok((fed, out))
            });
            calls += 1;
            let keep = match step {
                Ok((fed, out)) => {
                    progressed |= fed || !out.is_empty();
                    slot.deliver(out)
                }
                Err(e) => {
                    slot.fail(e);
                    false
                }
            };
            if !keep {
                slots.remove(id);
            }
        }
        if !progressed {
            return;
        }
    }
}

/// Sessions whose stream has ended and whose audio is all in: the final frames, then
/// [`Event::Finished`].
fn finish_ended(slots: &mut Slots<'_>) {
    let ended: Vec<u64> = slots
        .iter()
        .filter(|(_, s)| s.ready_to_finish())
        .map(|(id, _)| *id)
        .collect();
    for id in ended {
        if let Some(mut slot) = slots.remove(&id) {
            match slot.session.finish() {
                Ok(frames) => {
                    if !slot.deliver(frames) {
                        continue;
                    }
                    if slot.session.is_done() {
                        let _ = slot.events.try_send(Event::Finished);
                    } else {
                        slot.fail("the session did not finish".into());
                    }
                }
                Err(e) => slot.fail(e.to_string()),
            }
        }
    }
}

/// Applies one command. Words and interrupts compute the frames they make ready right away;
/// audio goes to the session's backlog, fed by the worker loop within the output budget.
fn handle<'m>(
    model: &'m StreamModel,
    slots: &mut Slots<'m>,
    dirty: &mut HashSet<u64>,
    cmd: Command,
) {
    let id = match &cmd {
        Command::Open { .. } => {
            open(model, slots, cmd);
            return;
        }
        Command::Close(id) => {
            slots.remove(id);
            dirty.remove(id);
            return;
        }
        Command::Credit(_) => return,
        Command::Pcm(id, _)
        | Command::Words(id, _)
        | Command::Control(id, ..)
        | Command::Interrupt(id)
        | Command::End(id) => *id,
    };
    let Some(slot) = slots.get_mut(&id) else {
        return;
    };
    let keep = match apply(slot, dirty, cmd) {
        Applied::Nothing => true,
        Applied::Frames(Ok(frames)) => slot.deliver(frames),
        Applied::Frames(Err(e)) => {
            slot.fail(e.to_string());
            false
        }
        Applied::Drop => false,
    };
    if !keep {
        slots.remove(&id);
        dirty.remove(&id);
    }
}

/// What a command did to its session.
enum Applied {
    /// Nothing to send.
    Nothing,
    /// Frames made ready, or the model's failure (the session is dropped).
    Frames(Result<Vec<Frame>, ModelError>),
    /// The session must be dropped (its event has been sent).
    Drop,
}

/// Creates a session (or reports why it could not be created).
fn open<'m>(model: &'m StreamModel, slots: &mut Slots<'m>, cmd: Command) {
    let Command::Open {
        id,
        config,
        pace,
        events,
        shared,
    } = cmd
    else {
        return;
    };
    match StreamSession::new(model, config) {
        Ok(session) => {
            slots.insert(
                id,
                Slot {
                    session,
                    pace,
                    events,
                    shared,
                    backlog: Vec::new(),
                    ending: false,
                },
            );
        }
        Err(e) => {
            let _ = events.try_send(Event::Failed(e.to_string()));
        }
    }
}

/// Applies a per-session command to its slot.
fn apply(slot: &mut Slot<'_>, dirty: &mut HashSet<u64>, cmd: Command) -> Applied {
    match cmd {
        Command::Pcm(_, pcm) => {
            if slot.ending {
                let n = pcm.len();
                let _ = slot.shared.backlog.fetch_update(
                    std::sync::atomic::Ordering::AcqRel,
                    std::sync::atomic::Ordering::Acquire,
                    |b| Some(b.saturating_sub(n)),
                );
            } else {
                slot.backlog.extend_from_slice(&pcm);
            }
            Applied::Nothing
        }
        Command::Words(_, words) => match slot.session.push_words(&words) {
            Err(e @ ModelError::TooManyWords { .. }) => {
                let _ = slot.events.try_send(Event::WordsRefused(e.to_string()));
                Applied::Drop
            }
            result => Applied::Frames(result),
        },
        Command::Control(_, speaker, intensity) => Applied::Frames(
            slot.session
                .set_control(speaker, intensity)
                .map(|()| Vec::new()),
        ),
        Command::Interrupt(id) => {
            // The interrupt refers to all audio received so far: feed the whole backlog.
            let all = slot.backlog.len();
            if let Err(e) = slot.feed(all) {
                slot.fail(e);
                return Applied::Drop;
            }
            dirty.remove(&id);
            Applied::Frames(slot.session.interrupt())
        }
        Command::End(_) => {
            slot.ending = true;
            Applied::Nothing
        }
        Command::Open { .. } | Command::Close(_) | Command::Credit(_) => Applied::Nothing,
    }
}

/// One batched step over every session that received audio since the last step.
fn advance<'m>(model: &'m StreamModel, slots: &mut Slots<'m>, dirty: &mut HashSet<u64>) {
    if dirty.is_empty() {
        return;
    }
    let mut ids = Vec::with_capacity(dirty.len());
    let mut sessions: Vec<&mut StreamSession<'m>> = Vec::with_capacity(dirty.len());
    for (id, slot) in slots.iter_mut() {
        if dirty.contains(id) {
            ids.push(*id);
            sessions.push(&mut slot.session);
        }
    }
    dirty.clear();
    if sessions.is_empty() {
        return;
    }
    let started = Instant::now();
    let result = advance_sessions(model, &mut sessions);
    metrics::histogram!(m::STEP_SECONDS).record(started.elapsed().as_secs_f64());
    metrics::histogram!(m::STEP_BATCH).record(sessions.len() as f64);
    drop(sessions);
    let outputs: Vec<(u64, Result<Vec<Frame>, String>)> = match result {
        Ok(frames) => ids.into_iter().zip(frames.into_iter().map(Ok)).collect(),
        Err(e) => {
            // Isolate the failure: step each session alone so one bad session cannot
            // take the others down.
            warn!("batched step failed ({e}); retrying sessions one by one");
            ids.into_iter()
                .map(|id| {
                    let r = match slots.get_mut(&id) {
                        Some(slot) => advance_sessions(model, &mut [&mut slot.session])
                            .map(|mut v| v.pop().unwrap_or_default())
                            .map_err(|e| e.to_string()),
                        None => Ok(Vec::new()),
                    };
                    (id, r)
                })
                .collect()
        }
    };
    for (id, out) in outputs {
        let keep = match (slots.get(&id), out) {
            (Some(slot), Ok(frames)) => slot.deliver(frames),
            (Some(slot), Err(e)) => {
                slot.fail(e);
                false
            }
            (None, _) => true,
        };
        if !keep {
            slots.remove(&id);
        }
    }
}

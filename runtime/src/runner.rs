//! A [`Session`] on a thread of its own that owns the device and runs requests one after another,
//! so several callers (the server's connections, Python threads) share one GPU without
//! interleaving their steps, and a caller can wait without holding anything (a socket's pings,
//! the Python GIL). With `Batching::coalesce` the requests that queue together run as one
//! batched step (the server's dynamic batching).

use crate::error::{Error, Result};
use crate::metadata::Metadata;
use crate::request::Request;
use crate::session::{Options, Reply, Session, Steps};
use std::collections::VecDeque;
use std::sync::{mpsc, Arc};
use std::time::Instant;

/// Where a request's answer goes: a channel (`submit`), or whatever a caller brings (the server's
/// async connections bring theirs).
pub trait Answer: Send + 'static {
    /// Whether the caller still waits for the answer. A request whose caller has gone (a client that
    /// disconnected while it waited in the queue) is dropped unrun.
    fn wanted(&self) -> bool {
        true
    }
    fn send(self: Box<Self>, answer: Result<Reply>);
}

impl Answer for mpsc::Sender<Result<Reply>> {
    fn send(self: Box<Self>, answer: Result<Reply>) {
        // A caller that stopped waiting does not want it.
        let _ = mpsc::Sender::send(&self, answer);
    }
}

enum Job {
    Act {
        /// Boxed: a request is large, and the queue holds many jobs of other kinds.
        request: Box<Request>,
        answer: Box<dyn Answer>,
        /// When it was queued: a request that waited for the device already has had its window.
        queued: Instant,
    },
    /// Requests that run as batches (`Steps::act_batch`), each answered in its own place.
    Together(Vec<(Request, Box<dyn Answer>)>),
    /// Compile a geometry ahead of its first request (`Steps::prepare`).
    Prepare { view_sizes: Vec<(usize, usize)>, with_state: bool, done: mpsc::Sender<Result<()>> },
}

/// A running policy thread. Cloning gives another handle to the same thread; the thread ends when
/// the last handle is dropped.
#[derive(Clone)]
pub struct Runner {
    queue: mpsc::Sender<Job>,
    /// The device thread, joined by the last handle's `close`.
    thread: Arc<std::thread::JoinHandle<()>>,
    pub metadata: Metadata,
}

impl Runner {
    /// Start the thread; returns once the policy is loaded (or failed to load).
    pub fn start(opts: Options) -> Result<Runner> {
        let (queue, jobs) = mpsc::channel::<Job>();
        let (ready_tx, ready) = mpsc::channel::<Result<Metadata>>();
        let thread = std::thread::Builder::new()
            .name("worldtokens-device".into())
            .spawn(move || match Session::open(&opts) {
                Ok(session) => {
                    let _ = ready_tx.send(Ok(session.metadata.clone()));
                    work(&session, &jobs);
                }
                Err(e) => {
                    let _ = ready_tx.send(Err(e));
                }
            })
            .map_err(|e| stopped(format!("cannot start the policy thread: {e}")))?;
        let metadata = ready.recv().map_err(|_| stopped("the policy thread stopped while loading".into()))??;
        Ok(Runner { queue, thread: Arc::new(thread), metadata })
    }

    /// Queue a request; the answer arrives on the returned channel.
    pub fn submit(&self, request: Request) -> Result<mpsc::Receiver<Result<Reply>>> {
        let (reply, rx) = mpsc::channel();
        self.submit_to(request, Box::new(reply))?;
        Ok(rx)
    }

    /// Queue a request whose answer goes to `answer`, in arrival order with every other.
    pub fn submit_to(&self, request: Request, answer: Box<dyn Answer>) -> Result<()> {
        self.queue.send(Job::Act { request: Box::new(request), answer, queued: Instant::now() }).map_err(|_| gone())
    }

    /// Queue requests that run as batches (those of one view geometry in one step, up to
    /// `Batching::max_batch`; `Steps::act_batch`), each answer to its own `answer`.
    pub fn submit_together(&self, requests: Vec<(Request, Box<dyn Answer>)>) -> Result<()> {
        self.queue.send(Job::Together(requests)).map_err(|_| gone())
    }

    /// Run requests as batches (`submit_together`) and wait for every answer, each in its
    /// request's place.
    pub fn act_batch(&self, requests: Vec<Request>) -> Result<Vec<Result<Reply>>> {
        let (answers, waits): (Vec<_>, Vec<_>) = requests
            .into_iter()
            .map(|r| {
                let (tx, rx) = mpsc::channel();
                ((r, Box::new(tx) as Box<dyn Answer>), rx)
            })
            .unzip();
        self.submit_together(answers)?;
        waits.into_iter().map(|rx| rx.recv().map_err(|_| gone())).collect()
    }

    /// Compile the step for views of these sizes (`(width, height)` per camera) now, in the
    /// queue's order, and wait until it is ready (`Steps::prepare`).
    pub fn prepare(&self, view_sizes: Vec<(usize, usize)>, with_state: bool) -> Result<()> {
        let (done, rx) = mpsc::channel();
        self.queue.send(Job::Prepare { view_sizes, with_state, done }).map_err(|_| gone())?;
        rx.recv().map_err(|_| gone())?
    }

    /// Run a request and wait for its answer.
    pub fn act(&self, request: Request) -> Result<Reply> {
        self.submit(request)?.recv().map_err(|_| gone())?
    }
}

impl Runner {
    /// Drop this handle and, when it is the last one, wait until the device thread has run what
    /// was queued and released the device (a plain drop lets the thread finish on its own, which
    /// a library caller that unloads or exits next must not do).
    pub fn close(self) {
        let Runner { queue, thread, .. } = self;
        drop(queue);
        if let Ok(handle) = Arc::try_unwrap(thread) {
            // A panic on the device thread has already answered its callers with `gone()`.
            let _ = handle.join();
        }
    }
}

/// The device thread's loop: every job in arrival order, except that with `Batching::coalesce`
/// the single requests that queue together run as one batch (and a job that arrives meanwhile
/// waits for that batch).
fn work(session: &Session, jobs: &mpsc::Receiver<Job>) {
    let mut steps = Steps::new(session);
    let batching = &session.batching;
    let mut held: VecDeque<Job> = VecDeque::new();
    while let Some(job) = held.pop_front().or_else(|| jobs.recv().ok()) {
        match job {
            Job::Act { request, answer, queued } if answer.wanted() => match batching.coalesce {
                Some(window) if batching.max_batch > 1 => {
                    let mut batch = vec![(*request, answer)];
                    let deadline = queued + window;
                    // Jobs held back earlier come first; then whatever arrives in the window.
                    let mut looked = std::mem::take(&mut held).into_iter();
                    while batch.len() < batching.max_batch {
                        let next = match looked.next() {
                            Some(job) => job,
                            None => match jobs.recv_timeout(deadline.saturating_duration_since(Instant::now())) {
                                Ok(job) => job,
                                Err(_) => break,
                            },
                        };
                        match next {
                            Job::Act { request, answer, .. } if answer.wanted() => batch.push((*request, answer)),
                            Job::Act { .. } => {}
                            other => held.push_back(other),
                        }
                    }
                    held.extend(looked);
                    run_together(&mut steps, batch);
                }
                _ => answer.send(steps.act(&request)),
            },
            Job::Act { .. } => {}
            Job::Together(requests) => run_together(&mut steps, requests),
            Job::Prepare { view_sizes, with_state, done } => {
                let _ = done.send(steps.prepare(&view_sizes, with_state));
            }
        }
    }
}

/// Run requests as batches and answer each; those whose callers have gone are dropped unrun.
fn run_together(steps: &mut Steps, requests: Vec<(Request, Box<dyn Answer>)>) {
    let (requests, answers): (Vec<Request>, Vec<Box<dyn Answer>>) =
        requests.into_iter().filter(|(_, a)| a.wanted()).unzip();
    for (answer, reply) in answers.into_iter().zip(steps.act_batch(&requests)) {
        answer.send(reply);
    }
}

fn stopped(message: String) -> Error {
    Error::Stopped(message)
}

fn gone() -> Error {
    stopped("the policy thread has stopped".into())
}

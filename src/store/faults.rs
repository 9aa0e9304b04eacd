//! Storage faults on purpose: an [`ObjectStore`] wrapper that fails, cuts short or delays a
//! seeded fraction of the requests it passes on, so that every stage can be run against a store
//! that misbehaves the way real ones do (a GET that dies half-way through its body, a listing cut
//! off, a PUT or an upload part refused) and shown to finish identical or stop cleanly.
//!
//! A root wraps its store in one when [`FAULTS_ENV`] is set (see [`FaultPlan::parse`] for the
//! spelling); nothing else changes, so the run is exactly a user's run over a bad store. Each
//! decision is drawn from the seed, the request's kind and path, and how many requests of that
//! kind the process has made for that path before: the same run draws the same faults whatever
//! order its threads issue requests in, and a retry of a request draws afresh.

use std::collections::HashMap;
use std::fmt;
use std::ops::Range;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use async_trait::async_trait;
use bytes::Bytes;
use futures::stream::{BoxStream, StreamExt};
use object_store::path::Path;
use object_store::{
    CopyOptions, GetOptions, GetResult, GetResultPayload, ListResult, MultipartUpload, ObjectMeta,
    ObjectStore, PutMultipartOptions, PutOptions, PutPayload, PutResult, UploadPart,
};

/// The environment variable that turns fault injection on for every root a process opens.
pub const FAULTS_ENV: &str = "FLOWRET_STORE_FAULTS";

/// The name injected errors carry as their store, so a message says what failed it.
const INJECTOR: &str = "fault injection";

/// The kinds of request a plan may fault.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Op {
    /// A GET, ranged or whole, or a HEAD.
    Get,
    /// A whole-object PUT (conditional or not), or the completion of a multipart upload.
    Put,
    /// A listing.
    List,
    /// One part of a multipart upload.
    Part,
}

impl Op {
    const ALL: [Op; 4] = [Op::Get, Op::Put, Op::List, Op::Part];

    fn name(self) -> &'static str {
        match self {
            Op::Get => "get",
            Op::Put => "put",
            Op::List => "list",
            Op::Part => "part",
        }
    }
}

/// What happens to one request.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Fault {
    /// Passed on untouched.
    None,
    /// Refused before it reaches the store (nothing is written, nothing is read).
    Fail,
    /// A GET's body or a listing ends in an error part-way; a PUT or a part is refused.
    Cut,
    /// Passed on after [`FaultPlan::delay`].
    Delay,
}

/// Which requests fail, and how: fractions of the requests of the chosen kinds.
#[derive(Debug, Clone, PartialEq)]
pub struct FaultPlan {
    pub seed: u64,
    /// Share of requests refused outright.
    pub fail: f64,
    /// Share of requests cut short.
    pub cut: f64,
    /// Share of requests delayed by [`FaultPlan::delay`] and then passed on.
    pub delayed: f64,
    pub delay: Duration,
    /// The kinds of request faulted; the others always pass.
    pub ops: Vec<Op>,
    /// A store that goes down for good: every request of the chosen kinds after this many
    /// (counted over the process, in the order they arrive) is refused.
    pub down_after: Option<u64>,
    /// A file each fault appends one line to (`<kind> <fault> <path>`), so a test or an
    /// operator can count what was injected.
    pub log: Option<std::path::PathBuf>,
}

/// A plan's spelling that cannot be read.
#[derive(Debug, thiserror::Error)]
#[error("{FAULTS_ENV}={spec:?}: {what} (expected e.g. `seed=7,fail=0.05,cut=0.02,delay=0.1,delay_ms=20,ops=get+put+list+part`)")]
pub struct FaultPlanError {
    spec: String,
    what: String,
}

impl FaultPlan {
    /// The plan [`FAULTS_ENV`] spells, `None` when it is unset or empty.
    pub fn from_env() -> Result<Option<FaultPlan>, FaultPlanError> {
        match std::env::var(FAULTS_ENV) {
            Ok(v) if !v.trim().is_empty() => Self::parse(&v).map(Some),
            _ => Ok(None),
        }
    }

    /// Reads `seed=S,fail=F,cut=C,delay=D,delay_ms=MS,ops=get+put+list+part,down_after=N,
    /// log=FILE`: every key is optional (seed 0, no faults, 10 ms, every kind, never down, no
    /// log); the three shares are each in [0, 1] and together at most 1.
    pub fn parse(spec: &str) -> Result<FaultPlan, FaultPlanError> {
        let err = |what: String| FaultPlanError {
            spec: spec.to_string(),
            what,
        };
        let mut plan = FaultPlan {
            seed: 0,
            fail: 0.0,
            cut: 0.0,
            delayed: 0.0,
            delay: Duration::from_millis(10),
            ops: Op::ALL.to_vec(),
            down_after: None,
            log: None,
        };
        for item in spec.split(',').map(str::trim).filter(|s| !s.is_empty()) {
            let (key, value) = item
                .split_once('=')
                .ok_or_else(|| err(format!("`{item}` is not key=value")))?;
            let share = || -> Result<f64, FaultPlanError> {
                match value.parse::<f64>() {
                    Ok(x) if (0.0..=1.0).contains(&x) => Ok(x),
                    _ => Err(err(format!(
                        "{key} must be a share in [0, 1], not `{value}`"
                    ))),
                }
            };
            match key {
                "seed" => {
                    plan.seed = value
                        .parse()
                        .map_err(|_| err(format!("seed must be an integer, not `{value}`")))?
                }
                "fail" => plan.fail = share()?,
                "cut" => plan.cut = share()?,
                "delay" => plan.delayed = share()?,
                "delay_ms" => {
                    plan.delay = Duration::from_millis(value.parse().map_err(|_| {
                        err(format!(
                            "delay_ms must be whole milliseconds, not `{value}`"
                        ))
                    })?)
                }
                "ops" => {
                    plan.ops = value
                        .split('+')
                        .map(|o| {
                            Op::ALL
                                .into_iter()
                                .find(|x| x.name() == o)
                                .ok_or_else(|| err(format!("unknown request kind `{o}`")))
                        })
                        .collect::<Result<_, _>>()?
                }
                "log" => plan.log = Some(value.into()),
                "down_after" => {
                    plan.down_after = Some(value.parse().map_err(|_| {
                        err(format!("down_after must be a request count, not `{value}`"))
                    })?)
                }
                other => return Err(err(format!("unknown key `{other}`"))),
            }
        }
        if plan.fail + plan.cut + plan.delayed > 1.0 {
            return Err(err("fail + cut + delay exceed 1".into()));
        }
        Ok(plan)
    }
}

/// The error an injected fault returns: which request, and which of its kind it was.
#[derive(Debug)]
struct InjectedFault {
    op: Op,
    path: String,
    call: u64,
    how: &'static str,
}

impl fmt::Display for InjectedFault {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "injected fault: {} of {} {} (request {} of its kind for this path)",
            self.op.name(),
            self.path,
            self.how,
            self.call + 1
        )
    }
}

impl std::error::Error for InjectedFault {}

fn injected(op: Op, path: &Path, call: u64, how: &'static str) -> object_store::Error {
    object_store::Error::Generic {
        store: INJECTOR,
        source: Box::new(InjectedFault {
            op,
            path: path.to_string(),
            call,
            how,
        }),
    }
}

/// The decisions, shared by a store and its uploads.
#[derive(Debug)]
struct Dice {
    plan: FaultPlan,
    calls: Mutex<HashMap<(Op, String), u64>>,
    /// Requests of the faulted kinds so far, for [`FaultPlan::down_after`].
    seen: std::sync::atomic::AtomicU64,
}

impl Dice {
    /// Dice for `plan`, no request seen yet.
    fn new(plan: FaultPlan) -> Self {
        Dice {
            plan,
            calls: Mutex::new(HashMap::new()),
            seen: Default::default(),
        }
    }

    /// Draws the fate of the next `op` on `key`, and which request of its kind it is.
    fn roll(&self, op: Op, key: &str) -> (Fault, u64) {
        let call = {
            let mut calls = self.calls.lock().unwrap_or_else(|e| e.into_inner());
            let n = calls.entry((op, key.to_string())).or_insert(0);
            *n += 1;
            *n - 1
        };
        if !self.plan.ops.contains(&op) {
            return (Fault::None, call);
        }
        let stream = fnv1a(op.name().as_bytes(), key.as_bytes());
        let u = unit_interval(fmix64(self.plan.seed ^ fmix64(stream ^ fmix64(call))));
        let p = &self.plan;
        let seen = self.seen.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        let fault = if p.down_after.is_some_and(|n| seen >= n) || u < p.fail {
            Fault::Fail
        } else if u < p.fail + p.cut {
            Fault::Cut
        } else if u < p.fail + p.cut + p.delayed {
            Fault::Delay
        } else {
            Fault::None
        };
        if let (Some(log), false) = (&p.log, fault == Fault::None) {
            // One short line per write on an append-only file: lines from concurrent
            // requests do not interleave. A log that cannot be written is no reason to fail.
            let line = format!("{} {fault:?} {key}\n", op.name());
            let _ = std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(log)
                .and_then(|mut f| std::io::Write::write_all(&mut f, line.as_bytes()));
        }
        (fault, call)
    }

    /// A fault's first part: refuses (`Err`) or waits, and says whether to cut the answer.
    async fn enter(&self, op: Op, path: &Path) -> object_store::Result<Option<u64>> {
        let (fault, call) = self.roll(op, path.as_ref());
        match fault {
            Fault::None => Ok(None),
            Fault::Fail => Err(injected(op, path, call, "refused")),
            Fault::Delay => {
                tokio::time::sleep(self.plan.delay).await;
                Ok(None)
            }
            Fault::Cut => Ok(Some(call)),
        }
    }
}

/// MurmurHash3's 64-bit finalizer (Appleby): every input bit moves every output bit, so
/// neighbouring seeds, paths and call numbers draw unrelated values.
fn fmix64(mut h: u64) -> u64 {
    h ^= h >> 33;
    h = h.wrapping_mul(0xff51_afd7_ed55_8ccd);
    h ^= h >> 33;
    h = h.wrapping_mul(0xc4ce_b9fe_1a85_ec53);
    h ^ (h >> 33)
}

/// The top 53 bits of `h` as a value in [0, 1) (the mantissa an f64 holds exactly).
fn unit_interval(h: u64) -> f64 {
    (h >> 11) as f64 / (1u64 << 53) as f64
}

/// FNV-1a over two byte strings, a stable 64-bit stream id per request kind and path.
fn fnv1a(a: &[u8], b: &[u8]) -> u64 {
    // The FNV-1a 64-bit offset basis and prime (Fowler, Noll, Vo).
    const OFFSET: u64 = 0xcbf2_9ce4_8422_2325;
    const PRIME: u64 = 0x0000_0100_0000_01b3;
    a.iter()
        .chain(&[0u8])
        .chain(b)
        .fold(OFFSET, |h, &x| (h ^ u64::from(x)).wrapping_mul(PRIME))
}

/// An [`ObjectStore`] that faults requests as its [`FaultPlan`] says and passes the rest to
/// the store it wraps. Deletes and copies always pass.
#[derive(Debug)]
pub struct FaultyStore {
    inner: Arc<dyn ObjectStore>,
    dice: Arc<Dice>,
}

impl FaultyStore {
    /// Wraps `inner`.
    pub fn new(inner: Arc<dyn ObjectStore>, plan: FaultPlan) -> Self {
        FaultyStore {
            inner,
            dice: Arc::new(Dice::new(plan)),
        }
    }
}

impl fmt::Display for FaultyStore {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "FaultyStore({})", self.inner)
    }
}

/// A byte stream that ends in an error once it has passed on `keep` bytes.
fn cut_bytes(
    inner: BoxStream<'static, object_store::Result<Bytes>>,
    keep: u64,
    err: object_store::Error,
) -> BoxStream<'static, object_store::Result<Bytes>> {
    let mut left = keep;
    let mut err = Some(err);
    inner
        .map(Some)
        .chain(futures::stream::iter([None]))
        .filter_map(move |item| {
            let out = match item {
                _ if err.is_none() => None,
                Some(Ok(b)) if (b.len() as u64) < left => {
                    left -= b.len() as u64;
                    Some(Ok(b))
                }
                Some(Ok(b)) if left > 0 => {
                    let head = b.slice(..left as usize);
                    left = 0;
                    Some(Ok(head))
                }
                Some(Err(e)) => {
                    err = None;
                    Some(Err(e))
                }
                _ => err.take().map(Err),
            };
            futures::future::ready(out)
        })
        .boxed()
}

#[async_trait]
impl ObjectStore for FaultyStore {
    async fn put_opts(
        &self,
        location: &Path,
        payload: PutPayload,
        opts: PutOptions,
    ) -> object_store::Result<PutResult> {
        if let Some(call) = self.dice.enter(Op::Put, location).await? {
            return Err(injected(
                Op::Put,
                location,
                call,
                "cut off before it landed",
            ));
        }
        self.inner.put_opts(location, payload, opts).await
    }

    async fn put_multipart_opts(
        &self,
        location: &Path,
        opts: PutMultipartOptions,
    ) -> object_store::Result<Box<dyn MultipartUpload>> {
        let upload = self.inner.put_multipart_opts(location, opts).await?;
        Ok(Box::new(FaultyUpload {
            inner: upload,
            path: location.clone(),
            dice: Arc::clone(&self.dice),
        }))
    }

    async fn get_opts(
        &self,
        location: &Path,
        options: GetOptions,
    ) -> object_store::Result<GetResult> {
        let head = options.head;
        let cut = self.dice.enter(Op::Get, location).await?;
        let result = self.inner.get_opts(location, options).await?;
        let Some(call) = cut else {
            return Ok(result);
        };
        if head {
            return Err(injected(Op::Get, location, call, "cut off"));
        }
        let (meta, range, attributes) = (
            result.meta.clone(),
            result.range.clone(),
            result.attributes.clone(),
        );
        let keep = (range.end - range.start) / 2;
        let body = cut_bytes(
            result.into_stream(),
            keep,
            injected(Op::Get, location, call, "cut off part-way through its body"),
        );
        Ok(GetResult {
            payload: GetResultPayload::Stream(body),
            meta,
            range,
            attributes,
        })
    }

    async fn get_ranges(
        &self,
        location: &Path,
        ranges: &[Range<u64>],
    ) -> object_store::Result<Vec<Bytes>> {
        if let Some(call) = self.dice.enter(Op::Get, location).await? {
            return Err(injected(
                Op::Get,
                location,
                call,
                "cut off part-way through",
            ));
        }
        self.inner.get_ranges(location, ranges).await
    }

    fn delete_stream(
        &self,
        locations: BoxStream<'static, object_store::Result<Path>>,
    ) -> BoxStream<'static, object_store::Result<Path>> {
        self.inner.delete_stream(locations)
    }

    fn list(&self, prefix: Option<&Path>) -> BoxStream<'static, object_store::Result<ObjectMeta>> {
        let key = prefix.cloned().unwrap_or_default();
        let (fault, call) = self.dice.roll(Op::List, key.as_ref());
        let inner = self.inner.list(prefix);
        let delay = self.dice.plan.delay;
        match fault {
            Fault::None => inner,
            Fault::Fail => {
                futures::stream::iter([Err(injected(Op::List, &key, call, "refused"))]).boxed()
            }
            Fault::Delay => futures::stream::once(tokio::time::sleep(delay))
                .flat_map(move |_| futures::stream::empty())
                .chain(inner)
                .boxed(),
            Fault::Cut => {
                // Some entries, then the error: a listing whose connection dropped part-way.
                let keep = (call % 3) as usize;
                let err = injected(Op::List, &key, call, "cut off part-way");
                inner
                    .take(keep)
                    .chain(futures::stream::iter([Err(err)]))
                    .boxed()
            }
        }
    }

    async fn list_with_delimiter(&self, prefix: Option<&Path>) -> object_store::Result<ListResult> {
        let key = prefix.cloned().unwrap_or_default();
        if let Some(call) = self.dice.enter(Op::List, &key).await? {
            return Err(injected(Op::List, &key, call, "cut off part-way"));
        }
        self.inner.list_with_delimiter(prefix).await
    }

    async fn copy_opts(
        &self,
        from: &Path,
        to: &Path,
        options: CopyOptions,
    ) -> object_store::Result<()> {
        self.inner.copy_opts(from, to, options).await
    }
}

/// A multipart upload whose parts and completion may be faulted.
#[derive(Debug)]
struct FaultyUpload {
    inner: Box<dyn MultipartUpload>,
    path: Path,
    dice: Arc<Dice>,
}

#[async_trait]
impl MultipartUpload for FaultyUpload {
    fn put_part(&mut self, data: PutPayload) -> UploadPart {
        let (fault, call) = self.dice.roll(Op::Part, self.path.as_ref());
        let path = self.path.clone();
        match fault {
            Fault::None => self.inner.put_part(data),
            Fault::Fail | Fault::Cut => {
                let how = if fault == Fault::Fail {
                    "refused"
                } else {
                    "cut off part-way"
                };
                Box::pin(futures::future::ready(Err(injected(
                    Op::Part,
                    &path,
                    call,
                    how,
                ))))
            }
            Fault::Delay => {
                let part = self.inner.put_part(data);
                let delay = self.dice.plan.delay;
                Box::pin(async move {
                    tokio::time::sleep(delay).await;
                    part.await
                })
            }
        }
    }

    async fn complete(&mut self) -> object_store::Result<PutResult> {
        if let Some(call) = self.dice.enter(Op::Put, &self.path).await? {
            return Err(injected(
                Op::Put,
                &self.path,
                call,
                "cut off before it landed",
            ));
        }
        self.inner.complete().await
    }

    async fn abort(&mut self) -> object_store::Result<()> {
        self.inner.abort().await
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use futures::TryStreamExt;
    use object_store::memory::InMemory;
    use object_store::ObjectStoreExt;

    fn plan(spec: &str) -> FaultPlan {
        FaultPlan::parse(spec).unwrap()
    }

    fn block<F: std::future::Future>(f: F) -> F::Output {
        crate::store::runtime().block_on(f)
    }

    #[test]
    fn plans_are_read_and_bad_ones_named() {
        let p = plan("seed=7, fail=0.05,cut=0.02,delay=0.1,delay_ms=3,ops=get+part");
        assert_eq!(p.seed, 7);
        assert_eq!(p.ops, vec![Op::Get, Op::Part]);
        assert_eq!(p.delay, Duration::from_millis(3));
        for bad in [
            "fail=2",
            "seed=x",
            "ops=get+nope",
            "fail=0.6,cut=0.6",
            "what=1",
            "fail",
        ] {
            let e = FaultPlan::parse(bad).unwrap_err().to_string();
            assert!(e.contains(FAULTS_ENV) && e.contains(bad), "{e}");
        }
    }

    #[test]
    fn the_same_seed_faults_the_same_requests_and_shares_hold() {
        let draw = |seed: u64| -> Vec<Fault> {
            let dice = Dice::new(plan(&format!("seed={seed},fail=0.1,cut=0.1")));
            (0..2000)
                .map(|i| dice.roll(Op::Get, &format!("p/{}", i % 50)).0)
                .collect()
        };
        assert_eq!(draw(3), draw(3));
        assert_ne!(draw(3), draw(4));
        let v = draw(3);
        let fails = v.iter().filter(|f| **f == Fault::Fail).count();
        let cuts = v.iter().filter(|f| **f == Fault::Cut).count();
        assert!((150..250).contains(&fails), "{fails}");
        assert!((150..250).contains(&cuts), "{cuts}");
    }

    #[test]
    fn a_store_that_goes_down_refuses_everything_after() {
        let dice = Dice::new(plan("down_after=3,ops=get"));
        let fates: Vec<Fault> = (0..6)
            .map(|i| dice.roll(Op::Get, &i.to_string()).0)
            .collect();
        assert_eq!(fates[..3], [Fault::None; 3]);
        assert_eq!(fates[3..], [Fault::Fail; 3]);
        assert_eq!(
            dice.roll(Op::List, "x").0,
            Fault::None,
            "lists are not faulted"
        );
    }

    #[test]
    fn a_cut_get_ends_in_an_error_never_in_short_bytes() {
        let inner: Arc<dyn ObjectStore> = Arc::new(InMemory::new());
        let path = Path::from("a/b");
        block(inner.put(&path, PutPayload::from(vec![7u8; 1000]))).unwrap();
        let store = FaultyStore::new(inner, plan("cut=1,ops=get"));
        let got = block(async { store.get(&path).await?.bytes().await });
        let e = got.unwrap_err().to_string();
        assert!(e.contains("injected fault: get of a/b"), "{e}");
        let parts: Vec<object_store::Result<Bytes>> = block(async {
            store
                .get(&path)
                .await
                .unwrap()
                .into_stream()
                .collect()
                .await
        });
        let bytes: usize = parts
            .iter()
            .filter_map(|p| p.as_ref().ok())
            .map(Bytes::len)
            .sum();
        assert_eq!(bytes, 500);
        assert!(parts.last().unwrap().is_err());
    }

    #[test]
    fn refused_puts_write_nothing_and_cut_listings_end_in_an_error() {
        let inner: Arc<dyn ObjectStore> = Arc::new(InMemory::new());
        let store = FaultyStore::new(Arc::clone(&inner), plan("fail=1,ops=put"));
        let path = Path::from("x");
        assert!(block(store.put(&path, PutPayload::from_static(b"x"))).is_err());
        assert!(block(inner.head(&path)).is_err(), "nothing landed");
        for i in 0..5 {
            block(inner.put(&Path::from(format!("d/{i}")), PutPayload::from_static(b"y"))).unwrap();
        }
        let store = FaultyStore::new(inner, plan("cut=1,ops=list"));
        let listed: object_store::Result<Vec<ObjectMeta>> =
            block(store.list(Some(&Path::from("d"))).try_collect());
        assert!(listed.unwrap_err().to_string().contains("list of d"));
    }

    #[test]
    fn a_refused_part_fails_the_upload() {
        let inner: Arc<dyn ObjectStore> = Arc::new(InMemory::new());
        let store = FaultyStore::new(Arc::clone(&inner), plan("fail=1,ops=part"));
        let path = Path::from("big");
        let r = block(async {
            let mut up = store.put_multipart(&path).await?;
            up.put_part(PutPayload::from(vec![1u8; 10])).await?;
            up.complete().await
        });
        assert!(r.unwrap_err().to_string().contains("part of big"));
        assert!(
            block(inner.head(&path)).is_err(),
            "no object became visible"
        );
    }
}

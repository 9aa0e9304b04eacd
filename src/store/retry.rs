//! Retries of the requests a transient store failure may be ridden out by: [`retrying`] for
//! one request, and [`RetryingStore`], the store a root hands to other readers (DataFusion's
//! scans, the vector table), which retries every idempotent request it passes on.

use std::fmt;
use std::ops::Range;
use std::sync::Arc;

use async_trait::async_trait;
use bytes::Bytes;
use futures::stream::{BoxStream, StreamExt, TryStreamExt};
use object_store::path::Path;
use object_store::{
    CopyOptions, GetOptions, GetResult, GetResultPayload, ListResult, MultipartUpload, ObjectMeta,
    ObjectStore, PutMode, PutMultipartOptions, PutOptions, PutPayload, PutResult,
};

/// Tries of one request to the root's store before its error is final. object_store's HTTP
/// clients already retry a request that gets no answer or a 5xx (10 times by default, with
/// backoff); what reaches here is what they do not retry: a body that broke off after its
/// headers, a listing cut part-way, or a request whose own retries ran out. A few more tries,
/// seconds apart at most, ride out a store's brief unavailability; a lasting outage still
/// stops the stage, with the error, to be resumed.
pub const STORE_ATTEMPTS: u32 = 4;

/// The wait before the second try; it doubles before each later one (25, 50, 100 ms).
const RETRY_BACKOFF: std::time::Duration = std::time::Duration::from_millis(25);

/// Whether a store error may pass on a second try: the store's own catch-all for failed
/// requests. An answer (not found, already exists, a failed precondition, refused
/// permission, an unsupported request, a bad path) is final.
pub fn is_transient(e: &object_store::Error) -> bool {
    matches!(e, object_store::Error::Generic { .. })
}

/// Runs one idempotent request up to [`STORE_ATTEMPTS`] times while it fails transiently.
pub async fn retrying<T, F, Fut>(mut request: F) -> object_store::Result<T>
where
    F: FnMut() -> Fut,
    Fut: std::future::Future<Output = object_store::Result<T>>,
{
    let mut attempt = 0;
    loop {
        match request().await {
            Err(e) if is_transient(&e) && attempt + 1 < STORE_ATTEMPTS => {
                tokio::time::sleep(RETRY_BACKOFF * 2u32.pow(attempt)).await;
                attempt += 1;
            }
            done => return done,
        }
    }
}

/// An [`ObjectStore`] that retries, as [`retrying`] does, the requests a second try cannot
/// harm: GETs (a range read whole inside the retry; a whole object up to the response's
/// headers, a body broken off afterwards reaching the caller, who can ask again), HEADs,
/// listings, copies and PUTs that overwrite. A conditional PUT is passed on once: a try whose
/// answer was lost may have landed, and only the caller knows what it meant to create.
/// Multipart uploads and deletes pass through; their callers ([`crate::store::Root`]) retry
/// the whole upload, and each delete.
#[derive(Debug)]
pub struct RetryingStore {
    inner: Arc<dyn ObjectStore>,
}

impl RetryingStore {
    /// Wraps `inner`.
    pub fn new(inner: Arc<dyn ObjectStore>) -> Self {
        RetryingStore { inner }
    }
}

impl fmt::Display for RetryingStore {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "RetryingStore({})", self.inner)
    }
}

#[async_trait]
impl ObjectStore for RetryingStore {
    async fn put_opts(
        &self,
        location: &Path,
        payload: PutPayload,
        opts: PutOptions,
    ) -> object_store::Result<PutResult> {
        if matches!(opts.mode, PutMode::Overwrite) {
            retrying(|| self.inner.put_opts(location, payload.clone(), opts.clone())).await
        } else {
            self.inner.put_opts(location, payload, opts).await
        }
    }

    async fn put_multipart_opts(
        &self,
        location: &Path,
        opts: PutMultipartOptions,
    ) -> object_store::Result<Box<dyn MultipartUpload>> {
        self.inner.put_multipart_opts(location, opts).await
    }

    async fn get_opts(
        &self,
        location: &Path,
        options: GetOptions,
    ) -> object_store::Result<GetResult> {
        if options.range.is_none() || options.head {
            // A whole object streams to its reader; only the request itself is retried.
            return retrying(|| self.inner.get_opts(location, options.clone())).await;
        }
        // A range (what Parquet readers ask for) is read whole inside the retry, so a body cut
        // part-way is asked for again rather than handed on broken.
        retrying(|| async {
            let got = self.inner.get_opts(location, options.clone()).await?;
            let (meta, range, attributes) =
                (got.meta.clone(), got.range.clone(), got.attributes.clone());
            let body = got.bytes().await?;
            Ok(GetResult {
                payload: GetResultPayload::Stream(futures::stream::iter([Ok(body)]).boxed()),
                meta,
                range,
                attributes,
            })
        })
        .await
    }

    async fn get_ranges(
        &self,
        location: &Path,
        ranges: &[Range<u64>],
    ) -> object_store::Result<Vec<Bytes>> {
        retrying(|| self.inner.get_ranges(location, ranges)).await
    }

    fn delete_stream(
        &self,
        locations: BoxStream<'static, object_store::Result<Path>>,
    ) -> BoxStream<'static, object_store::Result<Path>> {
        self.inner.delete_stream(locations)
    }

    fn list(&self, prefix: Option<&Path>) -> BoxStream<'static, object_store::Result<ObjectMeta>> {
        // A listing is retried whole: one cut part-way would otherwise repeat or lose entries.
        let inner = Arc::clone(&self.inner);
        let prefix = prefix.cloned();
        futures::stream::once(async move {
            retrying(|| inner.list(prefix.as_ref()).try_collect::<Vec<_>>()).await
        })
        .flat_map(|listed| match listed {
            Ok(all) => futures::stream::iter(all.into_iter().map(Ok)).boxed(),
            Err(e) => futures::stream::iter([Err(e)]).boxed(),
        })
        .boxed()
    }

    async fn list_with_delimiter(&self, prefix: Option<&Path>) -> object_store::Result<ListResult> {
        retrying(|| self.inner.list_with_delimiter(prefix)).await
    }

    async fn copy_opts(
        &self,
        from: &Path,
        to: &Path,
        options: CopyOptions,
    ) -> object_store::Result<()> {
        retrying(|| self.inner.copy_opts(from, to, options.clone())).await
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::store::faults::{FaultPlan, FaultyStore};
    use object_store::memory::InMemory;
    use object_store::ObjectStoreExt;

    fn block<F: std::future::Future>(f: F) -> F::Output {
        crate::store::runtime().block_on(f)
    }

    #[test]
    fn reads_and_listings_ride_out_a_store_that_fails_a_third_of_its_requests() {
        let inner: Arc<dyn ObjectStore> = Arc::new(InMemory::new());
        for i in 0..20 {
            let data = PutPayload::from(vec![i as u8; 100]);
            block(inner.put(&Path::from(format!("d/{i:02}")), data)).unwrap();
        }
        let plan = FaultPlan::parse("seed=5,fail=0.15,cut=0.15,ops=get+list").unwrap();
        let faulty: Arc<dyn ObjectStore> = Arc::new(FaultyStore::new(inner, plan));
        let store = RetryingStore::new(Arc::clone(&faulty));
        let (mut bare_failures, mut failures) = (0, 0);
        for i in 0..20 {
            let p = Path::from(format!("d/{i:02}"));
            bare_failures += block(faulty.get_range(&p, 10..60)).is_err() as usize;
            match block(store.get_range(&p, 10..60)) {
                Ok(b) => assert_eq!(b, vec![i as u8; 50]),
                Err(_) => failures += 1,
            }
            let listed: Vec<ObjectMeta> =
                match block(store.list(Some(&Path::from("d"))).try_collect()) {
                    Ok(v) => v,
                    Err(_) => {
                        failures += 1;
                        continue;
                    }
                };
            assert_eq!(listed.len(), 20, "a listing is whole or an error");
        }
        assert!(bare_failures > 0, "the plan faults requests");
        // Four tries each at a 0.3 fault share: about one request in a hundred still fails.
        assert!(failures <= 2, "{failures} of 40 failed after retries");
    }

    #[test]
    fn answers_are_final_and_conditional_puts_are_tried_once() {
        let inner: Arc<dyn ObjectStore> = Arc::new(InMemory::new());
        let store = RetryingStore::new(Arc::clone(&inner));
        let missing = block(store.get(&Path::from("nope"))).unwrap_err();
        assert!(matches!(missing, object_store::Error::NotFound { .. }));
        let plan = FaultPlan::parse("fail=1,ops=put").unwrap();
        let store = RetryingStore::new(Arc::new(FaultyStore::new(inner, plan)));
        let opts = PutOptions {
            mode: PutMode::Create,
            ..Default::default()
        };
        let e = block(store.put_opts(&Path::from("x"), PutPayload::from_static(b"x"), opts));
        assert!(e.unwrap_err().to_string().contains("request 1 of its kind"));
    }
}

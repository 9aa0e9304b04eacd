//! The dataset root: a local folder or an object-store URL (`file://`, `s3://`, `gs://`,
//! `az://`), and the atomic writes every stage commits through.
//!
//! Small files (ledger records, summaries) are single puts, which every object store makes
//! visible atomically. Large outputs are written to a staged local file first and committed
//! in one step: a rename beside the final name on a local root, an upload completed in one
//! request on an object store. A reader therefore sees a finished file or none, whatever
//! instant a process is killed at.

pub mod chunk_pool;
pub mod embedded_schema;
pub mod faults;
pub mod fixed_list;
pub mod layout;
pub mod parquet;
pub mod resident;
pub mod retry;
pub mod temp;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};

use bytes::Bytes;
use futures::{StreamExt, TryStreamExt};
use object_store::local::LocalFileSystem;
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload};
use url::Url;

use retry::{is_transient, retrying};

/// Errors of the dataset root. Each names the path it concerns.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("dataset root {root}: {what}")]
    Root { root: String, what: String },
    #[error("{path}: {source}")]
    Io {
        path: String,
        source: std::io::Error,
    },
    #[error("{path}: {source}")]
    Object {
        path: String,
        source: object_store::Error,
    },
    /// A path that would leave the root or name no object: a `.` or `..` segment, a NUL, or
    /// a leading `/`. Names from outside are checked before they become paths
    /// ([`layout::name_problem`]); this is the root's own guard.
    #[error("{root}: {rel:?} is not a path inside the root")]
    Escape { root: String, rel: String },
    #[error(transparent)]
    Faults(#[from] faults::FaultPlanError),
}

/// The shared runtime that drives object-store I/O for the synchronous stages. Stages call
/// into it from rayon threads; it is never entered from inside itself.
pub fn runtime() -> &'static tokio::runtime::Runtime {
    static RT: OnceLock<tokio::runtime::Runtime> = OnceLock::new();
    RT.get_or_init(|| {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("flowret-io")
            .enable_all()
            .build()
            .expect("tokio runtime")
    })
}

/// An object under the root: its path relative to the root, its size, and a version that
/// changes when it is rewritten (the store's ETag, else its modification time).
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ObjectInfo {
    pub rel: String,
    pub size: u64,
    pub version: String,
}

/// A dataset root.
#[derive(Clone)]
pub struct Root {
    display: String,
    url: Url,
    /// The store itself (behind the fault injector when one is asked for): the root's own
    /// requests, each retried where it may be.
    store: Arc<dyn ObjectStore>,
    /// `store` behind a [`retry::RetryingStore`]: what other readers get.
    retrying_store: Arc<dyn ObjectStore>,
    prefix: ObjectPath,
    local: Option<PathBuf>,
    /// fsync local files before making them visible (see [`Root::with_fsync`]).
    fsync: bool,
}

impl std::fmt::Debug for Root {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Root").field("url", &self.display).finish()
    }
}

static STAGE_COUNTER: AtomicU64 = AtomicU64::new(0);

impl Root {
    /// Opens a root that a reading command needs to exist already: a local folder that is not
    /// there is an error naming it, so a mistyped `--root` is reported as such instead of
    /// opening (and leaving behind) an empty root that lacks everything. An object-store prefix
    /// has no existence of its own; it opens as [`Root::open`] opens it.
    pub fn open_existing(spec: &str) -> Result<Root, StoreError> {
        let as_url = Url::parse(spec).ok().filter(|u| u.scheme().len() > 1);
        let local = match as_url {
            Some(u) if u.scheme() == "file" => u.to_file_path().ok(),
            Some(_) => None,
            None => Some(PathBuf::from(spec)),
        };
        if let Some(path) = local.filter(|p| !p.is_dir()) {
            let what = if path.exists() {
                "not a folder".to_string()
            } else {
                "no such folder (`flowret ingest` or `flowret demo` makes a root)".to_string()
            };
            return Err(StoreError::Root {
                root: spec.to_string(),
                what,
            });
        }
        Self::open(spec)
    }

    /// Opens a root: a local path (created if missing) or a URL. Cloud credentials come from
    /// the usual environment variables (`AWS_*`, `GOOGLE_*`, `AZURE_*`) and are never printed.
    pub fn open(spec: &str) -> Result<Root, StoreError> {
        let root_err = |what: String| StoreError::Root {
            root: spec.to_string(),
            what,
        };
        let as_url = Url::parse(spec).ok().filter(|u| u.scheme().len() > 1);
        let (local, url) = match as_url {
            Some(u) if u.scheme() == "file" => {
                let p = u
                    .to_file_path()
                    .map_err(|_| root_err("not a valid file:// URL".into()))?;
                (Some(p), None)
            }
            Some(u) => (None, Some(u)),
            None => (Some(PathBuf::from(spec)), None),
        };
        if let Some(path) = local {
            std::fs::create_dir_all(&path).map_err(|source| StoreError::Io {
                path: spec.to_string(),
                source,
            })?;
            let abs = std::fs::canonicalize(&path).map_err(|source| StoreError::Io {
                path: spec.to_string(),
                source,
            })?;
            let url = Url::from_directory_path(&abs)
                .map_err(|_| root_err("cannot form a file:// URL".into()))?;
            let prefix =
                ObjectPath::from_filesystem_path(&abs).map_err(|e| root_err(e.to_string()))?;
            let store = with_faults(Arc::new(LocalFileSystem::new()))?;
            return Ok(Root {
                display: abs.display().to_string(),
                url,
                retrying_store: Arc::new(retry::RetryingStore::new(Arc::clone(&store))),
                store,
                prefix,
                local: Some(abs),
                fsync: false,
            });
        }
        let url = url.expect("either local or url");
        let store: Arc<dyn ObjectStore> = match url.scheme() {
            "s3" | "s3a" => Arc::new(
                object_store::aws::AmazonS3Builder::from_env()
                    .with_url(url.as_str())
                    .build()
                    .map_err(|e| root_err(e.to_string()))?,
            ),
            "gs" => Arc::new(
                object_store::gcp::GoogleCloudStorageBuilder::from_env()
                    .with_url(url.as_str())
                    .build()
                    .map_err(|e| root_err(e.to_string()))?,
            ),
            "az" | "azure" | "abfs" | "abfss" => Arc::new(
                object_store::azure::MicrosoftAzureBuilder::from_env()
                    .with_url(url.as_str())
                    .build()
                    .map_err(|e| root_err(e.to_string()))?,
            ),
            other => {
                return Err(root_err(format!(
                    "unsupported scheme '{other}' (use a path, file://, s3://, gs:// or az://)"
                )))
            }
        };
        let prefix = ObjectPath::from(url.path().trim_matches('/'));
        let mut base = url.clone();
        base.set_path(&format!("/{}/", prefix.as_ref()).replace("//", "/"));
        let store = with_faults(store)?;
        Ok(Root {
            display: url.to_string(),
            url: base,
            retrying_store: Arc::new(retry::RetryingStore::new(Arc::clone(&store))),
            store,
            prefix,
            local: None,
            fsync: false,
        })
    }

    /// With `fsync`, every file committed to a local root is flushed to disk before it is
    /// renamed into place (and its folder after), so a power cut cannot leave a committed name
    /// over missing data. Without it (the default) commits are still atomic against process
    /// crashes, which is what resuming needs, and the engine checks committed outputs' sizes
    /// before trusting them. Object stores are durable on completion either way.
    pub fn with_fsync(mut self, fsync: bool) -> Self {
        self.fsync = fsync;
        self
    }

    /// The root as the user gave it (a local path is made absolute).
    pub fn display(&self) -> &str {
        &self.display
    }

    /// The root URL, ending in `/`.
    pub fn url(&self) -> &Url {
        &self.url
    }

    /// The object store behind the root, retrying what a second try cannot harm (see
    /// [`retry::RetryingStore`]): the store DataFusion and the vector table read through.
    pub fn object_store(&self) -> Arc<dyn ObjectStore> {
        Arc::clone(&self.retrying_store)
    }

    /// The local folder, when the root is local.
    pub fn local_path(&self) -> Option<&Path> {
        self.local.as_deref()
    }

    /// `rel` checked to stay inside the root (see [`StoreError::Escape`]).
    fn inside<'a>(&self, rel: &'a str) -> Result<&'a str, StoreError> {
        let escapes = rel.starts_with('/')
            || rel.contains('\0')
            || rel.split('/').any(|part| part == "." || part == "..");
        if escapes {
            return Err(StoreError::Escape {
                root: self.display.clone(),
                rel: rel.to_string(),
            });
        }
        Ok(rel)
    }

    fn path(&self, rel: &str) -> Result<ObjectPath, StoreError> {
        let mut p = self.prefix.clone();
        for part in self.inside(rel)?.split('/').filter(|s| !s.is_empty()) {
            p = p.join(part);
        }
        Ok(p)
    }

    fn rel_of(&self, p: &ObjectPath) -> String {
        p.prefix_match(&self.prefix)
            .map(|parts| {
                parts
                    .map(|x| x.as_ref().to_string())
                    .collect::<Vec<_>>()
                    .join("/")
            })
            .unwrap_or_else(|| p.to_string())
    }

    fn obj_err(&self, rel: &str) -> impl Fn(object_store::Error) -> StoreError + '_ {
        let path = format!("{}/{}", self.display.trim_end_matches('/'), rel);
        move |source| StoreError::Object {
            path: path.clone(),
            source,
        }
    }

    /// Reads a whole object, `None` if it does not exist.
    pub fn read(&self, rel: &str) -> Result<Option<Bytes>, StoreError> {
        runtime().block_on(self.get_opt(rel))
    }

    /// One whole-object GET, body included, retried as [`retrying`] says: `None` for a missing
    /// object.
    async fn get_opt(&self, rel: &str) -> Result<Option<Bytes>, StoreError> {
        let path = self.path(rel)?;
        let got = retrying(|| async {
            match self.store.get(&path).await {
                Ok(r) => r.bytes().await.map(Some),
                Err(object_store::Error::NotFound { .. }) => Ok(None),
                Err(e) => Err(e),
            }
        })
        .await;
        got.map_err(self.obj_err(rel))
    }

    /// Reads many whole objects, [`READ_MANY_CONCURRENCY`] requests in flight at a time
    /// (local roots read them in turn); `None` for each that does not exist. In `rels`' order.
    pub fn read_many(&self, rels: &[String]) -> Result<Vec<Option<Bytes>>, StoreError> {
        if self.local.is_some() {
            return rels.iter().map(|r| self.read(r)).collect();
        }
        runtime().block_on(async {
            futures::stream::iter(rels.iter().map(|rel| self.get_opt(rel)))
                .buffered(READ_MANY_CONCURRENCY)
                .try_collect()
                .await
        })
    }

    /// Writes a small object atomically (a single put). A local root writes a staged file and
    /// renames it into place, as object_store's own local put does, but under flowret's staged
    /// name: a process killed between the two leaves a file that [`Root::remove_dead_staging`]
    /// knows, where object_store's `NAME#N` temporary would stay beside the record for good.
    pub fn write(&self, rel: &str, data: Bytes) -> Result<(), StoreError> {
        if self.local.is_some() {
            let staged = self.stage(rel)?;
            std::fs::write(staged.path(), &data).map_err(|source| StoreError::Io {
                path: staged.path().display().to_string(),
                source,
            })?;
            return staged.commit();
        }
        let path = self.path(rel)?;
        let payload = PutPayload::from(data);
        runtime()
            .block_on(retrying(|| self.store.put(&path, payload.clone())))
            .map_err(self.obj_err(rel))?;
        Ok(())
    }

    /// Writes a small object only if none exists under `rel` yet, atomically: `Ok(true)` when
    /// this call created it, `Ok(false)` when one was already there (left untouched). Object
    /// stores get a conditional put (`If-None-Match: *` on S3); a local root links a staged
    /// file into place, which fails where the name exists. A store that cannot put
    /// conditionally is written unconditionally when the object is absent (the check and the
    /// put are then two steps).
    pub fn write_new(&self, rel: &str, data: Bytes) -> Result<bool, StoreError> {
        if let Some(local) = &self.local {
            let final_path = local.join(self.inside(rel)?);
            let staged = self.stage(rel)?;
            std::fs::write(staged.path(), &data).map_err(io_error_at(staged.path()))?;
            if self.fsync {
                sync_file(staged.path())?;
            }
            // Dropping `staged` removes the staged name; the link keeps the bytes.
            return match std::fs::hard_link(staged.path(), &final_path) {
                Ok(()) => {
                    if self.fsync {
                        sync_parent_dir(&final_path)?;
                    }
                    Ok(true)
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => Ok(false),
                Err(e) => Err(io_error_at(&final_path)(e)),
            };
        }
        let path = self.path(rel)?;
        let opts = object_store::PutOptions {
            mode: object_store::PutMode::Create,
            ..Default::default()
        };
        let payload = PutPayload::from(data.clone());
        let failed_before = std::cell::Cell::new(false);
        let put = runtime().block_on(retrying(|| {
            let put = self.store.put_opts(&path, payload.clone(), opts.clone());
            let failed_before = &failed_before;
            async move {
                let r = put.await;
                if r.as_ref().is_err_and(is_transient) {
                    failed_before.set(true);
                }
                r
            }
        }));
        match put {
            Ok(_) => Ok(true),
            // An attempt that failed may still have landed (the store wrote it, the answer was
            // lost): the object then holds exactly these bytes, and this call created it.
            Err(object_store::Error::AlreadyExists { .. })
                if failed_before.get() && self.read(rel)?.as_ref() == Some(&data) =>
            {
                Ok(true)
            }
            Err(object_store::Error::AlreadyExists { .. }) => Ok(false),
            Err(object_store::Error::NotImplemented { .. }) => {
                if self.read(rel)?.is_some() {
                    return Ok(false);
                }
                self.write(rel, data)?;
                Ok(true)
            }
            Err(e) => Err(self.obj_err(rel)(e)),
        }
    }

    /// Deletes an object; a missing object is not an error.
    pub fn delete(&self, rel: &str) -> Result<(), StoreError> {
        let path = self.path(rel)?;
        match runtime().block_on(retrying(|| self.store.delete(&path))) {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(self.obj_err(rel)(e)),
        }
    }

    /// Lists every object under `rel` (recursively), sorted by path.
    pub fn list(&self, rel: &str) -> Result<Vec<ObjectInfo>, StoreError> {
        let path = self.path(rel)?;
        if let Some(local) = &self.local {
            // LocalFileSystem errors on a missing folder; an empty listing is what callers mean.
            if !local.join(rel).exists() {
                return Ok(vec![]);
            }
        }
        let mut out: Vec<ObjectInfo> = runtime()
            .block_on(retrying(|| {
                self.store
                    .list(Some(&path))
                    .map_ok(|m| ObjectInfo {
                        rel: self.rel_of(&m.location),
                        size: m.size,
                        version: m
                            .e_tag
                            .clone()
                            .unwrap_or_else(|| m.last_modified.to_rfc3339()),
                    })
                    .try_collect()
            }))
            .map_err(self.obj_err(rel))?;
        out.sort_by(|a, b| a.rel.cmp(&b.rel));
        Ok(out)
    }

    /// A local file to write a large output into, committed to `rel` by
    /// [`StagedFile::commit`]; dropped uncommitted, it is removed and `rel` is untouched.
    pub fn stage(&self, rel: &str) -> Result<StagedFile, StoreError> {
        let n = STAGE_COUNTER.fetch_add(1, Ordering::Relaxed);
        let pid = std::process::id();
        let temp = match &self.local {
            Some(local) => {
                let final_path = local.join(self.inside(rel)?);
                let dir = final_path.parent().expect("rel has a parent").to_path_buf();
                std::fs::create_dir_all(&dir).map_err(|source| StoreError::Io {
                    path: dir.display().to_string(),
                    source,
                })?;
                let name = final_path
                    .file_name()
                    .and_then(|s| s.to_str())
                    .unwrap_or("out");
                dir.join(layout::staging_name(name, pid, n, temp::host_name()))
            }
            None => temp::temp_file_path("stage", n),
        };
        Ok(StagedFile {
            root: self.clone(),
            rel: rel.to_string(),
            temp,
            committed: false,
        })
    }

    /// Removes staged files left in `rel` by processes of this host that no longer run (a
    /// killed worker's leftovers). Files of running processes are left alone, and so are
    /// those of other hosts (workers sharing a root on a network file system), whose
    /// processes this host cannot see.
    pub fn remove_dead_staging(&self, rel: &str) -> Result<usize, StoreError> {
        let Some(local) = &self.local else {
            return Ok(0);
        };
        let mut removed = 0;
        for p in local_files(&local.join(self.inside(rel)?)) {
            let Some(name) = p.file_name().and_then(|s| s.to_str()) else {
                continue;
            };
            if let Some((pid, host)) = layout::staging_owner(name) {
                let here = host.is_none_or(|h| h == temp::host_name());
                if here && !temp::process_running(pid) && std::fs::remove_file(&p).is_ok() {
                    removed += 1;
                }
            }
        }
        Ok(removed)
    }
}

/// Every file under a local folder, recursively, sorted; a missing folder has none.
pub fn local_files(dir: &Path) -> Vec<PathBuf> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).into_iter().flatten().flatten() {
            let p = e.path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p);
            }
        }
    }
    out.sort();
    out
}

/// `store` behind the [`faults::FaultyStore`] that [`faults::FAULTS_ENV`] asks for, if any.
fn with_faults(store: Arc<dyn ObjectStore>) -> Result<Arc<dyn ObjectStore>, StoreError> {
    Ok(match faults::FaultPlan::from_env()? {
        Some(plan) => Arc::new(faults::FaultyStore::new(store, plan)),
        None => store,
    })
}

/// Object reads [`Root::read_many`] keeps in flight: a ledger of 10^4 records is read in
/// about 10^4 / 32 round trips instead of 10^4 (object stores serve far more parallel GETs;
/// 32 stays well under S3's per-prefix request rate and a client's connection pool).
pub const READ_MANY_CONCURRENCY: usize = 32;

/// Size of each part when uploading a staged file to an object store.
const UPLOAD_PART_BYTES: usize = 16 << 20;

/// Parts of one upload in flight at a time: several requests overlap while the memory an
/// upload holds stays at this many parts (64 MiB), whatever the file's size.
const UPLOAD_PARTS_IN_FLIGHT: usize = 4;

/// Uploads the local file `temp` to `path` as one multipart upload, which becomes visible only
/// when it completes. An upload that fails part-way is aborted, so the store keeps none of its
/// parts.
async fn upload_file(
    store: &dyn ObjectStore,
    path: &ObjectPath,
    temp: &Path,
) -> object_store::Result<()> {
    let mut upload = store.put_multipart(path).await?;
    let sent = async {
        let local = |source: std::io::Error| object_store::Error::Generic {
            store: "local staged file",
            source: Box::new(source),
        };
        let mut file = std::fs::File::open(temp).map_err(local)?;
        let mut in_flight = futures::stream::FuturesUnordered::new();
        loop {
            let part = read_part(&mut file, UPLOAD_PART_BYTES).map_err(local)?;
            if part.is_empty() {
                break;
            }
            in_flight.push(upload.put_part(PutPayload::from(part)));
            while in_flight.len() >= UPLOAD_PARTS_IN_FLIGHT {
                in_flight.next().await.transpose()?;
            }
        }
        while let Some(done) = in_flight.next().await {
            done?;
        }
        Ok(())
    }
    .await;
    let done = match sent {
        Ok(()) => upload.complete().await.map(drop),
        Err(e) => Err(e),
    };
    if done.is_err() {
        // Best effort: the error that stopped the upload is the one worth reporting.
        let _ = upload.abort().await;
    }
    done
}

/// Up to `size` bytes from `file`, fewer only at its end (every part but the last has one
/// size, as some stores require).
fn read_part(file: &mut std::fs::File, size: usize) -> std::io::Result<Vec<u8>> {
    let mut part = Vec::with_capacity(size);
    std::io::Read::read_to_end(&mut std::io::Read::take(&mut *file, size as u64), &mut part)?;
    Ok(part)
}

/// Maps an I/O error to a [`StoreError`] naming `path`.
fn io_error_at(path: &Path) -> impl Fn(std::io::Error) -> StoreError {
    let path = path.display().to_string();
    move |source| StoreError::Io {
        path: path.clone(),
        source,
    }
}

/// Flushes a file's bytes to disk.
fn sync_file(path: &Path) -> Result<(), StoreError> {
    std::fs::File::open(path)
        .and_then(|f| f.sync_all())
        .map_err(io_error_at(path))
}

/// Flushes the directory entry of `path` (a new name is durable only once its directory is).
fn sync_parent_dir(path: &Path) -> Result<(), StoreError> {
    match path.parent() {
        Some(dir) => sync_file(dir),
        None => Ok(()),
    }
}

/// A large output being written; see [`Root::stage`].
pub struct StagedFile {
    root: Root,
    rel: String,
    temp: PathBuf,
    committed: bool,
}

impl StagedFile {
    /// The local path to write to.
    pub fn path(&self) -> &Path {
        &self.temp
    }

    /// Makes the written file visible under its final name, atomically.
    pub fn commit(mut self) -> Result<(), StoreError> {
        match &self.root.local {
            Some(local) => {
                let final_path = local.join(&self.rel);
                if self.root.fsync {
                    sync_file(&self.temp)?;
                }
                std::fs::rename(&self.temp, &final_path).map_err(io_error_at(&final_path))?;
                if self.root.fsync {
                    sync_parent_dir(&final_path)?;
                }
            }
            None => {
                let path = self.root.path(&self.rel)?;
                runtime()
                    .block_on(retrying(|| {
                        upload_file(self.root.store.as_ref(), &path, &self.temp)
                    }))
                    .map_err(self.root.obj_err(&self.rel))?;
                let _ = std::fs::remove_file(&self.temp);
            }
        }
        self.committed = true;
        Ok(())
    }
}

impl Drop for StagedFile {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_file(&self.temp);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_this_host_s_dead_staged_files_are_removed() {
        let dir = tempfile::tempdir().unwrap();
        let root = Root::open(dir.path().to_str().unwrap()).unwrap();
        let folder = dir.path().join("t");
        std::fs::create_dir_all(&folder).unwrap();
        // No process runs with the largest pid Linux can give (2^22).
        let dead = 4_194_304;
        let here = temp::host_name();
        let names = [
            layout::staging_name("a.parquet", dead, 0, here),
            layout::staging_name("b.parquet", dead, 1, "another-host"),
            layout::staging_name("c.parquet", std::process::id(), 2, here),
            format!(".d.parquet{}{dead}-3", layout::STAGING_INFIX),
        ];
        for n in &names {
            std::fs::write(folder.join(n), b"x").unwrap();
        }
        assert_eq!(root.remove_dead_staging("t").unwrap(), 2);
        let left: Vec<bool> = names.iter().map(|n| folder.join(n).exists()).collect();
        assert_eq!(left, [false, true, true, false]);
    }

    #[test]
    fn paths_that_leave_the_root_are_refused_before_any_io() {
        let dir = tempfile::tempdir().unwrap();
        let root = Root::open(dir.path().join("root").to_str().unwrap()).unwrap();
        for rel in [
            "../x",
            "a/../../x",
            "./a",
            "/etc/passwd",
            "a/\0b",
            "policies/../../p",
        ] {
            let escaped = |r: Result<(), StoreError>| matches!(r, Err(StoreError::Escape { .. }));
            assert!(escaped(root.read(rel).map(drop)), "read {rel:?}");
            assert!(
                escaped(root.write(rel, Bytes::from_static(b"x"))),
                "write {rel:?}"
            );
            assert!(
                escaped(root.write_new(rel, Bytes::from_static(b"x")).map(drop)),
                "{rel:?}"
            );
            assert!(escaped(root.list(rel).map(drop)), "list {rel:?}");
            assert!(escaped(root.stage(rel).map(drop)), "stage {rel:?}");
            assert!(escaped(root.delete(rel)), "delete {rel:?}");
        }
        // Nothing was written beside the root.
        let beside: Vec<_> = std::fs::read_dir(dir.path()).unwrap().flatten().collect();
        assert_eq!(beside.len(), 1);
        // Names with dots inside a segment are ordinary names.
        root.write("a..b/c.d", Bytes::from_static(b"x")).unwrap();
        assert_eq!(
            root.read("a..b/c.d").unwrap().unwrap(),
            Bytes::from_static(b"x")
        );
    }
}

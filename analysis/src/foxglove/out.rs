//! The MCAP file of a replay or a served session's log: Foxglove's protobuf
//! schemas and JSON channels, one sequence, atomic or in place.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use foxglove::Encode;
use navthinker_runfiles::RunsError;
use serde_json::Value;

/// An MCAP file of protobuf (Foxglove's schemas) and JSON channels. Made
/// with [`McapOut::create`] it is written under a temporary name until
/// [`McapOut::finish`] (removed if never finished); with
/// [`McapOut::create_in_place`], at its own name as it goes (a log that a
/// crash leaves readable up to its last chunk).
pub struct McapOut {
    w: Option<mcap::Writer<BufWriter<File>>>,
    /// By name and encoding (`foxglove.RawImage` can be both a JSON and a protobuf schema).
    schemas: BTreeMap<(String, String), u16>,
    channels: BTreeMap<String, u16>,
    seq: u32,
    tmp: PathBuf,
    path: PathBuf,
}

fn mcap_err(path: &Path, e: impl std::fmt::Display) -> RunsError {
    RunsError::file(path, format!("MCAP: {e}"))
}

impl McapOut {
    /// A file that appears at `path` when finished.
    pub fn create(path: &Path) -> Result<McapOut, RunsError> {
        Self::open(path, path.with_extension("mcap.tmp"), "navthinker")
    }

    /// A file written at `path` as it goes; `library` names the writer.
    pub fn create_in_place(path: &Path, library: &str) -> Result<McapOut, RunsError> {
        Self::open(path, path.to_path_buf(), library)
    }

    fn open(path: &Path, tmp: PathBuf, library: &str) -> Result<McapOut, RunsError> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| RunsError::io(dir, e))?;
        }
        let file = File::create(&tmp).map_err(|e| RunsError::io(&tmp, e))?;
        let w = mcap::WriteOptions::new()
            .compression(None)
            .profile("")
            .library(format!("{library} {}", env!("CARGO_PKG_VERSION")))
            .create(BufWriter::new(file))
            .map_err(|e| mcap_err(&tmp, e))?;
        Ok(McapOut {
            w: Some(w),
            schemas: BTreeMap::new(),
            channels: BTreeMap::new(),
            seq: 0,
            tmp,
            path: path.to_path_buf(),
        })
    }

    fn writer(&mut self) -> Result<&mut mcap::Writer<BufWriter<File>>, RunsError> {
        self.w.as_mut().ok_or_else(|| RunsError::file(&self.tmp, "already finished"))
    }

    fn channel(
        &mut self,
        topic: &str,
        schema: (&str, &str, &[u8]),
        encoding: &str,
    ) -> Result<u16, RunsError> {
        if let Some(&c) = self.channels.get(topic) {
            return Ok(c);
        }
        let tmp = self.tmp.clone();
        let key = (schema.0.to_string(), schema.1.to_string());
        let s = match self.schemas.get(&key) {
            Some(&s) => s,
            None => {
                let s = self
                    .writer()?
                    .add_schema(schema.0, schema.1, schema.2)
                    .map_err(|e| mcap_err(&tmp, e))?;
                self.schemas.insert(key, s);
                s
            }
        };
        let c = self
            .writer()?
            .add_channel(s, topic, encoding, &BTreeMap::new())
            .map_err(|e| mcap_err(&tmp, e))?;
        self.channels.insert(topic.to_string(), c);
        Ok(c)
    }

    fn raw(&mut self, channel_id: u16, t_ns: u64, data: &[u8]) -> Result<(), RunsError> {
        self.seq += 1;
        let h = mcap::records::MessageHeader {
            channel_id,
            sequence: self.seq,
            log_time: t_ns,
            publish_time: t_ns,
        };
        let tmp = self.tmp.clone();
        self.writer()?.write_to_known_channel(&h, data).map_err(|e| mcap_err(&tmp, e))
    }

    /// A message of one of Foxglove's schemas on `topic`.
    pub fn proto<M: Encode>(&mut self, topic: &str, t_ns: u64, msg: &M) -> Result<(), RunsError> {
        let c = match self.channels.get(topic) {
            Some(&c) => c,
            None => {
                let schema = M::get_schema().ok_or_else(|| {
                    RunsError::file(&self.tmp, format!("{topic}: the message type has no schema"))
                })?;
                self.channel(
                    topic,
                    (&schema.name, &schema.encoding, &schema.data),
                    &M::get_message_encoding(),
                )?
            }
        };
        let mut buf = Vec::with_capacity(msg.encoded_len().unwrap_or(256));
        msg.encode(&mut buf).map_err(|e| RunsError::file(&self.tmp, format!("{topic}: {e}")))?;
        self.raw(c, t_ns, &buf)
    }

    /// A JSON message on `topic`, its schema `(name, JSON schema)`.
    pub fn json(
        &mut self,
        topic: &str,
        schema: (&str, &str),
        t_ns: u64,
        msg: &Value,
    ) -> Result<(), RunsError> {
        let c = self.channel(topic, (schema.0, "jsonschema", schema.1.as_bytes()), "json")?;
        let data =
            serde_json::to_vec(msg).map_err(|e| RunsError::file(&self.tmp, e.to_string()))?;
        self.raw(c, t_ns, &data)
    }

    /// Where the file is (or will be, once finished).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Push what is buffered to the file.
    pub fn flush(&mut self) -> Result<(), RunsError> {
        let tmp = self.tmp.clone();
        self.writer()?.flush().map_err(|e| mcap_err(&tmp, e))
    }

    /// Writes the metadata record `name` (if any) and the summary, and
    /// gives the file its name.
    pub fn finish(
        mut self,
        metadata: Option<(&str, BTreeMap<String, String>)>,
    ) -> Result<PathBuf, RunsError> {
        let tmp = self.tmp.clone();
        let mut w = self.w.take().ok_or_else(|| RunsError::file(&tmp, "already finished"))?;
        if let Some((name, metadata)) = metadata {
            w.write_metadata(&mcap::records::Metadata { name: name.into(), metadata })
                .map_err(|e| mcap_err(&tmp, e))?;
        }
        w.finish().map_err(|e| mcap_err(&tmp, e))?;
        let file = w.into_inner().into_inner().map_err(|e| RunsError::io(&tmp, e.into_error()))?;
        file.sync_all().map_err(|e| RunsError::io(&tmp, e))?;
        if tmp != self.path {
            std::fs::rename(&tmp, &self.path).map_err(|e| RunsError::io(&self.path, e))?;
        }
        Ok(self.path.clone())
    }
}

impl Drop for McapOut {
    fn drop(&mut self) {
        // A replay never finished is not left behind half-written (a log written in place stays).
        if self.w.take().is_some() && self.tmp != self.path {
            let _ = std::fs::remove_file(&self.tmp);
        }
    }
}

impl std::fmt::Debug for McapOut {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("McapOut").field("path", &self.path).finish_non_exhaustive()
    }
}

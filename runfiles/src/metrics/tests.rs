//! Unit tests of the metrics writer: resume, a failed write and its rebuild, unreadable files.

use super::*;
use crate::DepthImage;

#[test]
fn metrics_resume_keeps_messages_up_to_the_checkpoint() {
    let dir = std::env::temp_dir().join(format!("navthinker-metrics-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap_or_default();
    let p = dir.join("metrics.mcap");
    let mut w = MetricsWriter::create(&p, None).expect("create");
    for u in 1..=5u64 {
        w.json("/train/stats", &serde_json::json!({"update": u, "env_step": u * 10}))
            .expect("write");
    }
    w.write(Metric::Depth(DepthImage::square("robot0", 2, &[0.0, 0.25, 0.5, 1.0]).at(5, 50)))
        .expect("image");
    w.finish().expect("finish");
    let mut w = MetricsWriter::create(&p, Some(3)).expect("reopen");
    w.json("/train/stats", &serde_json::json!({"update": 4, "env_step": 40})).expect("write");
    assert!(w.json("/no/such/topic", &serde_json::json!({})).is_err());
    w.finish().expect("finish");
    let bytes = std::fs::read(&p).expect("read");
    let ups: Vec<u64> = mcap::MessageStream::new(&bytes)
        .expect("mcap")
        .map(|m| {
            serde_json::from_slice::<Value>(&m.expect("message").data).expect("json")["update"]
                .as_u64()
                .unwrap_or(0)
        })
        .collect();
    assert_eq!(ups, vec![1, 2, 3, 4]);
    let _ = std::fs::remove_dir_all(&dir);
}

/// The disk fills up mid-run: the writes that fail are kept, the file is
/// rebuilt once there is room, and no message is lost or written twice.
#[test]
fn a_failed_write_loses_nothing_and_the_file_is_rebuilt() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicU64, Ordering};
    let dir = std::env::temp_dir().join(format!("navthinker-metrics-full-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap_or_default();
    let p = dir.join("metrics.mcap");
    let budget = Arc::new(AtomicU64::new(u64::MAX));
    test_budget::set(Some(budget.clone()));
    let mut w = MetricsWriter::create(&p, None).expect("create");
    let msg = |u: u64| serde_json::json!({"update": u, "env_step": u * 10, "pad": "x".repeat(200)});
    for u in 1..=3u64 {
        w.json("/train/stats", &msg(u)).expect("write");
    }
    w.flush().expect("flush");
    // The disk is full.
    budget.store(0, Ordering::SeqCst);
    for u in 4..=6u64 {
        w.json("/train/stats", &msg(u)).expect("kept");
    }
    assert!(w.flush().is_err(), "the file cannot be rebuilt on a full disk");
    assert_eq!(w.pending(), 3, "the messages since the last flush wait");
    w.json("/train/stats", &msg(7)).expect("kept while broken");
    assert!(w.flush().is_err());
    // Room again: the next flush rebuilds the file.
    budget.store(u64::MAX, Ordering::SeqCst);
    w.json("/train/stats", &msg(8)).expect("kept");
    w.flush().expect("rebuilt");
    assert_eq!(w.pending(), 0);
    w.json("/train/stats", &msg(9)).expect("write");
    w.finish().expect("finish");
    test_budget::set(None);
    let bytes = std::fs::read(&p).expect("read");
    let ups: Vec<u64> = mcap::MessageStream::new(&bytes)
        .expect("mcap")
        .map(|m| {
            serde_json::from_slice::<Value>(&m.expect("message").data).expect("json")["update"]
                .as_u64()
                .unwrap_or(0)
        })
        .collect();
    assert_eq!(ups, (1..=9).collect::<Vec<_>>(), "every message once, in order");
    let names: Vec<String> = std::fs::read_dir(&dir)
        .expect("list")
        .map(|e| e.expect("entry").file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, vec!["metrics.mcap".to_string()], "no temporary file left");
    let _ = std::fs::remove_dir_all(&dir);
}

/// A resumed file whose first flush fails: the messages copied from the
/// old file are in the new one before it replaces the old, so the
/// rebuild keeps them.
#[test]
fn a_failed_write_right_after_a_resume_keeps_the_copied_messages() {
    use std::sync::Arc;
    use std::sync::atomic::{AtomicU64, Ordering};
    let dir =
        std::env::temp_dir().join(format!("navthinker-metrics-resume-full-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap_or_default();
    let p = dir.join("metrics.mcap");
    let mut w = MetricsWriter::create(&p, None).expect("create");
    for u in 1..=3u64 {
        w.json("/train/stats", &serde_json::json!({"update": u, "env_step": u})).expect("write");
    }
    w.finish().expect("finish");
    let budget = Arc::new(AtomicU64::new(u64::MAX));
    test_budget::set(Some(budget.clone()));
    let mut w = MetricsWriter::create(&p, Some(3)).expect("resume");
    budget.store(0, Ordering::SeqCst);
    w.json("/train/stats", &serde_json::json!({"update": 4, "env_step": 4})).expect("kept");
    assert!(w.flush().is_err());
    budget.store(u64::MAX, Ordering::SeqCst);
    w.flush().expect("rebuilt");
    w.finish().expect("finish");
    test_budget::set(None);
    let bytes = std::fs::read(&p).expect("read");
    let ups: Vec<u64> = mcap::MessageStream::new(&bytes)
        .expect("mcap")
        .map(|m| {
            serde_json::from_slice::<Value>(&m.expect("message").data).expect("json")["update"]
                .as_u64()
                .unwrap_or(0)
        })
        .collect();
    assert_eq!(ups, vec![1, 2, 3, 4]);
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn an_unreadable_old_file_is_kept_aside_not_replaced() {
    let dir = std::env::temp_dir().join(format!("navthinker-metrics-aside-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap_or_default();
    let p = dir.join("metrics.mcap");
    for (i, old) in [b"not an mcap file at all".to_vec(), Vec::new()].into_iter().enumerate() {
        std::fs::write(&p, &old).expect("write");
        let mut w = MetricsWriter::create(&p, Some(3)).expect("resume over an unreadable file");
        let aside = w.set_aside().expect("set aside").to_path_buf();
        assert_eq!(std::fs::read(&aside).expect("kept"), old, "the old bytes, untouched");
        assert!(
            aside.to_string_lossy().ends_with(if i == 0 {
                ".mcap.unreadable"
            } else {
                ".mcap.unreadable.1"
            }),
            "{}",
            aside.display()
        );
        w.json("/train/stats", &serde_json::json!({"update": 4, "env_step": 40})).expect("write");
        w.finish().expect("finish");
        assert!(
            mcap::Summary::read(&std::fs::read(&p).expect("read")).expect("mcap").is_some(),
            "a new, valid file"
        );
    }
    let _ = std::fs::remove_dir_all(&dir);
}

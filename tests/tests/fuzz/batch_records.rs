//! A batch's record file (`batch-state/RUN/task-N.jsonl`): JSON lines,
//! of which a torn or foreign one costs that line alone.

use wedgelight_batch::state::parse_records;

pub fn target(data: &[u8]) {
    let lines = data.split(|&b| b == b'\n').count();
    let records: Vec<_> = parse_records(data).collect();
    assert!(
        records.len() <= lines,
        "{} records from {lines} lines",
        records.len()
    );
    // Each line stands alone: a record survives whatever follows it.
    if let Some(cut) = data.iter().position(|&b| b == b'\n') {
        let first: Vec<_> = parse_records(&data[..cut]).collect();
        let all: Vec<_> = parse_records(data).take(first.len()).collect();
        assert_eq!(first, all);
    }
}

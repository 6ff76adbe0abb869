//! Routing traces: the gates of every chunk with its episode, step, task and (when known) the expert's
//! stage, written and read as CSV or JSON; and how well the dominant query tracks the stage (the paper's "queries
//! specialize into primitives", measured): normalized mutual information and purity.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use serde::{Deserialize, Serialize};

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TraceRow {
    pub episode: usize,
    pub step: usize,
    pub task: String,
    /// The expert's stage label at this step (approach, grasp, ...), when the episode carries one.
    pub stage: Option<String>,
    /// Gates `p` over the N queries.
    pub gates: Vec<f32>,
}

impl TraceRow {
    /// The query with the largest gate.
    pub fn dominant(&self) -> usize {
        self.gates.iter().enumerate().fold((0, f32::NEG_INFINITY), |(bi, bv), (i, v)| if *v > bv { (i, *v) } else { (bi, bv) }).0
    }
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct RoutingTrace {
    pub rows: Vec<TraceRow>,
}

/// Agreement between the dominant query and the stage label.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct StageAgreement {
    /// `I(query; stage) / sqrt(H(query) H(stage))` in [0, 1] (0 when either is constant).
    pub nmi: f64,
    /// Fraction of steps whose stage is the most common stage of their dominant query.
    pub purity: f64,
    pub steps: usize,
}

fn entropy(counts: impl Iterator<Item = usize>, n: f64) -> f64 {
    counts.filter(|c| *c > 0).map(|c| c as f64 / n).map(|p| -p * p.ln()).sum()
}

impl RoutingTrace {
    pub fn push(&mut self, row: TraceRow) {
        self.rows.push(row);
    }

    /// Agreement over the labelled rows for which `keep` holds (e.g. one task); `None` without labels.
    pub fn stage_agreement(&self, keep: impl Fn(&TraceRow) -> bool) -> Option<StageAgreement> {
        let pairs: Vec<(usize, &str)> =
            self.rows.iter().filter(|r| keep(r)).filter_map(|r| r.stage.as_deref().map(|s| (r.dominant(), s))).collect();
        if pairs.is_empty() {
            return None;
        }
        let n = pairs.len() as f64;
        let mut joint: HashMap<(usize, &str), usize> = HashMap::new();
        let mut by_query: HashMap<usize, usize> = HashMap::new();
        let mut by_stage: HashMap<&str, usize> = HashMap::new();
        for (q, s) in &pairs {
            *joint.entry((*q, s)).or_default() += 1;
            *by_query.entry(*q).or_default() += 1;
            *by_stage.entry(s).or_default() += 1;
        }
        let mi: f64 = joint
            .iter()
            .map(|((q, s), c)| {
                let p = *c as f64 / n;
                p * (p / ((by_query[q] as f64 / n) * (by_stage[s] as f64 / n))).ln()
            })
            .sum();
        let (hq, hs) = (entropy(by_query.values().copied(), n), entropy(by_stage.values().copied(), n));
        let nmi = if hq > 0.0 && hs > 0.0 { (mi / (hq * hs).sqrt()).clamp(0.0, 1.0) } else { 0.0 };
        let mut best: BTreeMap<usize, usize> = BTreeMap::new();
        for ((q, _), c) in &joint {
            let b = best.entry(*q).or_default();
            *b = (*b).max(*c);
        }
        let purity = best.values().sum::<usize>() as f64 / n;
        Some(StageAgreement { nmi, purity, steps: pairs.len() })
    }

    /// `episode,step,task,stage,gate_0,…,gate_{N−1}`; written atomically.
    pub fn write_csv(&self, path: &Path) -> maq::Result<()> {
        let n = self.rows.first().map(|r| r.gates.len()).unwrap_or(0);
        let mut out = String::from("episode,step,task,stage");
        for i in 0..n {
            out += &format!(",gate_{i}");
        }
        out.push('\n');
        let quote = |s: &str| if s.contains([',', '"', '\n']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s.to_string() };
        for r in &self.rows {
            out += &format!("{},{},{},{}", r.episode, r.step, quote(&r.task), quote(r.stage.as_deref().unwrap_or("")));
            for g in &r.gates {
                out += &format!(",{g}");
            }
            out.push('\n');
        }
        maq::io::write_atomic(path, out.as_bytes())
    }

    /// Reads what [`write_csv`](Self::write_csv) writes (quoted fields included); an empty stage is `None`.
    pub fn read_csv(path: &Path) -> maq::Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| maq::Error::io(path, e))?;
        let bad = |message: String| maq::Error::file(path, message);
        let mut records = csv_records(&text).map_err(bad)?.into_iter();
        let Some((_, header)) = records.next() else {
            return Err(bad("empty file: expected the header episode,step,task,stage,gate_0,…".into()));
        };
        let gate_names_ok = header.iter().skip(4).enumerate().all(|(i, h)| *h == format!("gate_{i}"));
        if header.len() < 4 || header[..4] != ["episode", "step", "task", "stage"] || !gate_names_ok {
            return Err(bad(format!("line 1: expected the header episode,step,task,stage,gate_0,…, got {}", header.join(","))));
        }
        let (mut trace, mut lines) = (RoutingTrace::default(), Vec::new());
        for (line, fields) in records {
            if fields.len() != header.len() {
                return Err(bad(format!("line {line}: {} fields, the header has {}", fields.len(), header.len())));
            }
            let index = |i: usize| {
                fields[i].parse::<usize>().map_err(|_| bad(format!("line {line}: {} {:?} is not a whole number", header[i], fields[i])))
            };
            let gates = (4..fields.len())
                .map(|i| fields[i].parse::<f32>().map_err(|_| bad(format!("line {line}: {} {:?} is not a number", header[i], fields[i]))))
                .collect::<maq::Result<Vec<f32>>>()?;
            let stage = (!fields[3].is_empty()).then(|| fields[3].clone());
            trace.push(TraceRow { episode: index(0)?, step: index(1)?, task: fields[2].clone(), stage, gates });
            lines.push(line);
        }
        trace.checked(path, |row| format!("line {}", lines[row]))
    }

    pub fn write_json(&self, path: &Path) -> maq::Result<()> {
        maq::io::write_json(self, path)
    }

    pub fn read_json(path: &Path) -> maq::Result<Self> {
        maq::io::read_json::<Self>(path)?.checked(path, |row| format!("row {row}"))
    }

    /// The trace read from `path` if every row's gates are a distribution over the same N ≥ 1 queries
    /// (finite, in [0, 1], summing to 1 up to rounding), as a router's softmax gives them; else an error
    /// naming the row (where in the file: `locate(row index)`), since the plots and the stage agreement
    /// would silently misread it.
    fn checked(self, path: &Path, locate: impl Fn(usize) -> String) -> maq::Result<Self> {
        let n = self.rows.first().map_or(0, |r| r.gates.len());
        for (i, r) in self.rows.iter().enumerate() {
            let at = || format!("{} (episode {}, step {})", locate(i), r.episode, r.step);
            let sum: f32 = r.gates.iter().sum();
            let message = if r.gates.is_empty() {
                format!("{}: no gates", at())
            } else if r.gates.len() != n {
                format!("{}: {} gates, the first row has {n}", at(), r.gates.len())
            } else if r.gates.iter().any(|g| !(-GATE_ROUNDING..=1.0 + GATE_ROUNDING).contains(g)) || (sum - 1.0).abs() > GATE_ROUNDING {
                format!("{}: gates {:?} are not a distribution (each in [0, 1], summing to 1; these sum to {sum})", at(), r.gates)
            } else {
                continue;
            };
            return Err(maq::Error::file(path, message));
        }
        Ok(self)
    }
}

/// How far gates read back may stray from a distribution: a softmax's f32 rounding, summed over N queries.
const GATE_ROUNDING: f32 = 1e-3;

/// CSV records with the line each starts on: fields split on commas, `"…"` quoting with `""` for a quote
/// (so a quoted field may hold commas and newlines), `\r\n` or `\n` line ends, blank lines skipped.
fn csv_records(text: &str) -> Result<Vec<(usize, Vec<String>)>, String> {
    let mut records = Vec::new();
    let (mut fields, mut field) = (Vec::new(), String::new());
    let (mut line, mut start, mut quoted) = (1, 1, false);
    let mut chars = text.chars().peekable();
    while let Some(c) = chars.next() {
        match (quoted, c) {
            (true, '"') if chars.peek() == Some(&'"') => {
                chars.next();
                field.push('"');
            }
            (true, '"') => quoted = false,
            (true, c) => {
                line += usize::from(c == '\n');
                field.push(c);
            }
            (false, '"') if field.is_empty() => quoted = true,
            (false, ',') => fields.push(std::mem::take(&mut field)),
            (false, '\r') if chars.peek() == Some(&'\n') => {}
            (false, '\n') => {
                fields.push(std::mem::take(&mut field));
                if !(fields.len() == 1 && fields[0].is_empty()) {
                    records.push((start, std::mem::take(&mut fields)));
                }
                fields.clear(); // a skipped blank line leaves its one empty field behind
                line += 1;
                start = line;
            }
            (false, c) => field.push(c),
        }
    }
    if quoted {
        return Err(format!("line {start}: a quoted field is not closed"));
    }
    if !field.is_empty() || !fields.is_empty() {
        fields.push(field);
        records.push((start, fields));
    }
    Ok(records)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(step: usize, q: usize, stage: &str) -> TraceRow {
        let mut gates = vec![0.1; 3];
        gates[q] = 0.8;
        TraceRow { episode: 0, step, task: "insertion".into(), stage: Some(stage.into()), gates }
    }

    #[test]
    fn agreement_is_one_for_a_perfect_map_and_zero_for_independence() {
        let perfect = RoutingTrace { rows: vec![row(0, 0, "grasp"), row(1, 0, "grasp"), row(2, 2, "insert"), row(3, 2, "insert")] };
        let a = perfect.stage_agreement(|_| true).unwrap();
        assert!((a.nmi - 1.0).abs() < 1e-12 && a.purity == 1.0 && a.steps == 4);
        // Each query sees both stages equally: I = 0, purity 1/2.
        let independent = RoutingTrace { rows: vec![row(0, 0, "grasp"), row(1, 0, "insert"), row(2, 1, "grasp"), row(3, 1, "insert")] };
        let a = independent.stage_agreement(|_| true).unwrap();
        assert!(a.nmi.abs() < 1e-12 && a.purity == 0.5);
        // Hand-computed: queries {0: g, g, i}, {1: i}: purity 3/4.
        let partial = RoutingTrace { rows: vec![row(0, 0, "grasp"), row(1, 0, "grasp"), row(2, 0, "insert"), row(3, 1, "insert")] };
        let a = partial.stage_agreement(|_| true).unwrap();
        assert_eq!(a.purity, 0.75);
        let ln = f64::ln;
        // Joint: (0, grasp) 1/2, (0, insert) 1/4, (1, insert) 1/4; marginals q (3/4, 1/4), stage (1/2, 1/2).
        let mi = 0.5 * ln(0.5 / (0.75 * 0.5)) + 0.25 * ln(0.25 / (0.75 * 0.5)) + 0.25 * ln(0.25 / (0.25 * 0.5));
        let hq = -(0.75 * ln(0.75) + 0.25 * ln(0.25));
        let hs = -(2.0 * 0.5 * ln(0.5));
        assert!((a.nmi - mi / (hq * hs).sqrt()).abs() < 1e-12);
        assert!(RoutingTrace::default().stage_agreement(|_| true).is_none());
    }

    #[test]
    fn csv_and_json_round_trip() {
        let dir = std::env::temp_dir().join(format!("maq-trace-{}", std::process::id()));
        let mut t = RoutingTrace::default();
        t.push(TraceRow { episode: 1, step: 7, task: "pick, then place".into(), stage: None, gates: vec![0.25, 0.75] });
        t.write_csv(&dir.join("t.csv")).unwrap();
        let csv = std::fs::read_to_string(dir.join("t.csv")).unwrap();
        assert_eq!(csv, "episode,step,task,stage,gate_0,gate_1\n1,7,\"pick, then place\",,0.25,0.75\n");
        t.push(TraceRow { episode: 1, step: 8, task: "say \"hi\"\nthen go".into(), stage: Some("grasp".into()), gates: vec![0.1, 0.9] });
        t.write_csv(&dir.join("t2.csv")).unwrap();
        assert_eq!(RoutingTrace::read_csv(&dir.join("t2.csv")).unwrap(), t);
        t.write_json(&dir.join("t.json")).unwrap();
        assert_eq!(RoutingTrace::read_json(&dir.join("t.json")).unwrap(), t);
        let _ = std::fs::remove_dir_all(dir);
    }

    #[test]
    fn read_csv_names_the_line_at_fault() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.csv");
        let read = |text: &str| {
            std::fs::write(&p, text).unwrap();
            RoutingTrace::read_csv(&p).map_err(|e| e.to_string())
        };
        let ok = read("episode,step,task,stage,gate_0\r\n0,3,lift,,1\r\n\r\n").unwrap();
        assert_eq!(ok.rows, vec![TraceRow { episode: 0, step: 3, task: "lift".into(), stage: None, gates: vec![1.0] }]);
        let err = read("episode,step,task,stage,gate_0\n0,1,lift,,0.5\n0,x,lift,,0.5\n").unwrap_err();
        assert!(err.ends_with("t.csv: line 3: step \"x\" is not a whole number"), "{err}");
        let err = read("episode,step,task,stage,gate_0\n0,1,lift,,0.5,0.5\n").unwrap_err();
        assert!(err.contains("line 2: 6 fields, the header has 5"), "{err}");
        let err = read("episode,step,task,gate_0\n").unwrap_err();
        assert!(err.contains("line 1: expected the header"), "{err}");
        let err = read("episode,step,task,stage,gate_0\n0,1,\"lift,,0.5\n").unwrap_err();
        assert!(err.contains("line 2: a quoted field is not closed"), "{err}");
        assert!(read("").unwrap_err().contains("empty file"));
        // Gates must be a distribution: a NaN, a negative gate or a row summing to 2 is named.
        for row in ["0,1,lift,,nan,1", "0,1,lift,,-0.5,1.5", "0,1,lift,,1,1"] {
            let err = read(&format!("episode,step,task,stage,gate_0,gate_1\n0,0,lift,,0.5,0.5\n{row}\n")).unwrap_err();
            assert!(err.contains("t.csv: line 3 (episode 0, step 1): gates") && err.contains("not a distribution"), "{row}: {err}");
        }
    }

    #[test]
    fn json_traces_are_checked_alike() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.json");
        let mut t = RoutingTrace::default();
        t.push(TraceRow { episode: 0, step: 0, task: "lift".into(), stage: None, gates: vec![0.5, 0.5] });
        t.push(TraceRow { episode: 0, step: 1, task: "lift".into(), stage: None, gates: vec![1.0] });
        t.write_json(&p).unwrap();
        let err = RoutingTrace::read_json(&p).unwrap_err().to_string();
        assert!(err.contains("row 1 (episode 0, step 1): 1 gates, the first row has 2"), "{err}");
    }
}

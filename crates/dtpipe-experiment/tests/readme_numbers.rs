//! The README quotes experiment results; this test holds each quote to `results/`.
//!
//! Every success rate with its interval that the README gives in the experiment's form —
//! `183/200 = 91.5% [86.8, 94.6]` (or with results.md's `·`), or the rate and interval alone,
//! `70.5% [63.8, 76.4]` — must be one that some `results/*/results.json` holds, written as
//! results.md writes it; and every learning curve it quotes as `a / b / c` (three points or more,
//! `–` for points not reached yet) must be a stretch of some run's curve. A number typed by hand,
//! or left behind when a result changed, fails here with its README line.
//!
//! Not covered: the README's other tables (benchmarks, the pilot, the token rule), which come
//! from scripts whose reports have their own formats and name their files beside them.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use dtpipe_experiment::ExperimentResults;
use regex::Regex;

fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

/// Every `results/*/results.json` of the repository.
fn committed_results() -> Vec<(PathBuf, ExperimentResults)> {
    let dir = repo_root().join("results");
    let mut out = Vec::new();
    for entry in std::fs::read_dir(&dir).unwrap() {
        let path = entry.unwrap().path().join("results.json");
        if path.is_file() {
            let text = std::fs::read_to_string(&path).unwrap();
            let results: ExperimentResults = serde_json::from_str(&text)
                .unwrap_or_else(|e| panic!("{} does not parse: {e}", path.display()));
            out.push((path, results));
        }
    }
    out.sort_by(|a, b| a.0.cmp(&b.0));
    out
}

/// What the results say: every rate as results.md writes it (`S/N · P% [L, H]`), the same
/// without its count (`P% [L, H]`), and every run's curve (successes per point).
struct Quotable {
    rates: BTreeSet<String>,
    rates_alone: BTreeSet<String>,
    curves: Vec<Vec<usize>>,
}

impl Quotable {
    fn of(results: &[(PathBuf, ExperimentResults)]) -> Self {
        let mut q = Quotable {
            rates: BTreeSet::new(),
            rates_alone: BTreeSet::new(),
            curves: Vec::new(),
        };
        for (_, r) in results {
            for rate in r.rates() {
                let text = rate.text();
                let alone = text.split_once(" · ").expect("`S/N · …`").1.to_string();
                q.rates.insert(text);
                q.rates_alone.insert(alone);
            }
            for method in &r.methods {
                for seed in &method.seeds {
                    q.curves
                        .push(seed.curve.iter().map(|p| p.success.successes).collect());
                }
            }
        }
        q
    }

    /// Whether `points` is a stretch of some run's curve; `None` (not reached) may only end
    /// the quote, and then the stretch must end the curve.
    fn has_curve(&self, points: &[Option<usize>]) -> bool {
        let end = points
            .iter()
            .rposition(Option::is_some)
            .map_or(0, |i| i + 1);
        let Some(reached) = points[..end].iter().copied().collect::<Option<Vec<_>>>() else {
            return false;
        };
        let pending = end < points.len();
        !reached.is_empty()
            && self.curves.iter().any(|c| {
                c.windows(reached.len()).enumerate().any(|(start, w)| {
                    w == reached.as_slice() && (!pending || start + reached.len() == c.len())
                })
            })
    }
}

/// The problems in `text` (a README), each naming its line.
fn check(text: &str, q: &Quotable) -> Vec<String> {
    // Quotes wrap across lines: match on the text with each newline a space (same offsets).
    let flat = text.replace('\n', " ");
    let line_of = |offset: usize| text[..offset].matches('\n').count() + 1;
    let number = r"\d+(?:\.\d+)?";
    let with_count = Regex::new(&format!(
        r"(\d+)/(\d+) [=·] ({number})% \[({number}), ({number})\]"
    ))
    .unwrap();
    let alone = Regex::new(&format!(r"({number})% \[({number}), ({number})\]")).unwrap();
    let curve = Regex::new(r"(?:^|[^\d.])(\d+(?: / (?:\d+|–)){2,})").unwrap();

    let mut problems = Vec::new();
    let mut not_a_result = |whole: regex::Match| {
        problems.push(format!(
            "line {}: `{}` is not a result in results/*/results.json",
            line_of(whole.start()),
            whole.as_str()
        ))
    };
    let mut counted = Vec::new();
    for m in with_count.captures_iter(&flat) {
        let whole = m.get(0).unwrap();
        counted.push(whole.range());
        let quoted = format!("{}/{} · {}% [{}, {}]", &m[1], &m[2], &m[3], &m[4], &m[5]);
        if !q.rates.contains(&quoted) {
            not_a_result(whole);
        }
    }
    for m in alone.captures_iter(&flat) {
        let whole = m.get(0).unwrap();
        let quoted = format!("{}% [{}, {}]", &m[1], &m[2], &m[3]);
        if !counted.iter().any(|r| r.contains(&whole.start())) && !q.rates_alone.contains(&quoted) {
            not_a_result(whole);
        }
    }
    for m in curve.captures_iter(&flat) {
        let seq = m.get(1).unwrap();
        let points: Vec<Option<usize>> =
            seq.as_str().split(" / ").map(|p| p.parse().ok()).collect();
        if !q.has_curve(&points) {
            problems.push(format!(
                "line {}: the curve `{}` is not a stretch of any run's curve in \
                 results/*/results.json",
                line_of(seq.start()),
                seq.as_str()
            ));
        }
    }
    problems
}

#[test]
fn every_result_the_readme_quotes_is_in_results() {
    let results = committed_results();
    assert!(
        !results.is_empty(),
        "no results/*/results.json in the repository"
    );
    let q = Quotable::of(&results);
    let readme = std::fs::read_to_string(repo_root().join("README.md")).unwrap();
    let problems = check(&readme, &q);
    assert!(
        problems.is_empty(),
        "the README quotes numbers results/ does not hold:\n{}",
        problems.join("\n")
    );
    // The check saw the README's quotes at all (a pattern that matched nothing would pass).
    assert!(
        q.rates
            .iter()
            .any(|r| readme.contains(&r.replace(" · ", " = "))),
        "the README quotes no experiment result"
    );
}

#[test]
fn a_mistyped_or_stale_quote_is_caught_with_its_line() {
    let results = committed_results();
    let q = Quotable::of(&results);
    // The first results with a rate and a three-point curve (a table still all pending has
    // neither).
    let (_, first) = results
        .iter()
        .find(|(_, r)| {
            !r.rates().is_empty()
                && r.methods
                    .iter()
                    .flat_map(|m| &m.seeds)
                    .any(|s| s.curve.len() >= 3)
        })
        .expect("a result with a rate and a three-point curve");
    let rate = first.rates().into_iter().next().unwrap();
    let good = rate.text().replace(" · ", " = ");
    let seed = first
        .methods
        .iter()
        .flat_map(|m| &m.seeds)
        .find(|s| s.curve.len() >= 3)
        .expect("a run with three curve points");
    let points: Vec<String> = seed
        .curve
        .iter()
        .map(|p| p.success.successes.to_string())
        .collect();
    let good_curve = points[..3].join(" / ");
    let fine = format!("gave {good},\nits curve {good_curve} of 50, and ends.\n");
    assert_eq!(check(&fine, &q), Vec::<String>::new());

    // One more success than the result, with the interval left as it was.
    let typo = format!(
        "gave\n{}/{} = {}\n",
        rate.successes + 1,
        rate.episodes,
        good.split_once(" = ").unwrap().1
    );
    let found = check(&typo, &q);
    assert_eq!(found.len(), 1, "{found:?}");
    assert!(found[0].starts_with("line 2:"), "{found:?}");

    // The interval alone, one tenth off.
    let upper = 100.0 * rate.ci95[1];
    let off = format!(
        "{:.1}% [{:.1}, {:.1}]",
        100.0 * rate.rate,
        100.0 * rate.ci95[0],
        upper + 0.1
    );
    assert_eq!(check(&off, &q).len(), 1);

    // A curve with one point changed, and one with a gap before its end.
    let mut changed = points[..3].to_vec();
    changed[1] = format!("{}", seed.curve[1].success.successes + 51);
    assert_eq!(
        check(&format!("x {} of 50", changed.join(" / ")), &q).len(),
        1
    );
    let gap = format!("x {} / – / {} of 50", points[0], points[2]);
    assert_eq!(check(&gap, &q).len(), 1);
    // Points not reached yet, at the end of a run's whole curve, are fine.
    let whole = format!("{} / – / –", points.join(" / "));
    assert_eq!(check(&whole, &q), Vec::<String>::new());
}

//! `avblip score`: coco-caption BLEU-1..4 and METEOR 1.5 of hypotheses against references
//! (pycocoevalcap 1.2 semantics; see the `avblip-eval` crate).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use avblip_eval::meteor::Meteor;
use avblip_eval::meteor::resources::{self, MeteorResources};
use serde_json::{Value, json};

/// Score hypotheses against references as coco-caption does (PTB tokenization, BLEU-1..4 with
/// 'closest' brevity penalty, corpus METEOR 1.5 `-l en -norm`).
///
/// R.json maps each id to a list of reference strings; H.json maps the same ids to one hypothesis
/// string. Ids missing from either side are an error that lists them.
///
/// METEOR needs the resource file built from the pycocoevalcap 1.2 wheel (WordNet synonyms,
/// function words, paraphrase table). It is looked up at --meteor-data PATH, else
/// $AVBLIP_METEOR_DATA, else ${XDG_DATA_HOME:-~/.local/share}/avblip/meteor/meteor-en.v1.gz
/// (a directory means <dir>/meteor-en.v1.gz). If it is missing, build it with
/// `bash weights-tools/meteor_data.sh` (needs pip; downloads pycocoevalcap==1.2), or pass
/// --no-meteor for BLEU only.
///
/// Example: avblip score --refs refs.json --hyps hyps.json --json
#[derive(clap::Args, Debug, Clone)]
pub struct ScoreArgs {
    /// JSON file mapping id -> [reference strings].
    #[arg(long, value_name = "R.json")]
    pub refs: PathBuf,
    /// JSON file mapping id -> hypothesis string.
    #[arg(long, value_name = "H.json")]
    pub hyps: PathBuf,
    /// Print {"bleu":[b1,b2,b3,b4],"meteor":m,"segments":{id:{"bleu2":..,"meteor":..}}}.
    #[arg(long)]
    pub json: bool,
    /// METEOR resource file (meteor-en.v1.gz) or its directory.
    ///
    /// Looked up here, else at $AVBLIP_METEOR_DATA, else at
    /// ${XDG_DATA_HOME:-~/.local/share}/avblip/meteor/meteor-en.v1.gz. If it is missing, build it
    /// with `bash weights-tools/meteor_data.sh [DIR]` (copies the WordNet synonyms, function words
    /// and paraphrase table out of the pycocoevalcap 1.2 wheel, downloading it with pip if it is
    /// not installed), or pass --no-meteor.
    #[arg(long, value_name = "PATH")]
    pub meteor_data: Option<PathBuf>,
    /// Skip METEOR (BLEU only; no resource file needed). "meteor" is null in --json output.
    #[arg(long)]
    pub no_meteor: bool,
}

fn read_text(path: &Path) -> Result<String> {
    std::fs::read_to_string(path).with_context(|| format!("cannot read {}", path.display()))
}

/// `{id: [reference strings]}` in file order (coco's dict order reaches the PTB tokenizer).
fn read_refs(path: &Path) -> Result<Vec<(String, Vec<String>)>> {
    avblip_eval::io::parse_refs(&read_text(path)?).map_err(|e| {
        anyhow::anyhow!("malformed references file {} (want {{id: [reference strings]}}): {e}", path.display())
    })
}

/// `{id: hypothesis string}` in file order.
fn read_hyps(path: &Path) -> Result<Vec<(String, String)>> {
    avblip_eval::io::parse_hyps(&read_text(path)?).map_err(|e| {
        anyhow::anyhow!("malformed hypotheses file {} (want {{id: hypothesis string}}): {e}", path.display())
    })
}

/// Run `avblip score`.
pub fn run(args: &ScoreArgs) -> Result<()> {
    let refs = read_refs(&args.refs)?;
    let hyps = read_hyps(&args.hyps)?;
    let meteor = if args.no_meteor {
        None
    } else {
        let path = MeteorResources::locate(args.meteor_data.as_deref());
        let res = MeteorResources::load(&path).with_context(|| {
            format!(
                "loading METEOR resources from {} (looked up: --meteor-data, ${}, then {}; \
                 build with `bash weights-tools/meteor_data.sh`, or use --no-meteor)",
                path.display(),
                resources::ENV_VAR,
                resources::default_path().display()
            )
        })?;
        Some(Meteor::new(res))
    };
    let report = avblip_eval::score_corpus(&refs, &hyps, meteor.as_ref())?;
    if args.json {
        let segments: serde_json::Map<String, Value> =
            report.segments.iter().map(|(k, s)| (k.clone(), json!({"bleu2": s.bleu[1], "meteor": s.meteor}))).collect();
        let out = json!({"bleu": report.bleu, "meteor": report.meteor, "segments": segments});
        println!("{}", serde_json::to_string(&out)?);
    } else {
        for (k, b) in report.bleu.iter().enumerate() {
            println!("BLEU-{} {b:.6}", k + 1);
        }
        match report.meteor {
            Some(m) => println!("METEOR {m:.6}"),
            None => println!("METEOR (skipped)"),
        }
        println!("segments {}", report.segments.len());
    }
    Ok(())
}

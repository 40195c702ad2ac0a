//! `harness train`: behaviour cloning on demo files, and `harness train-tokenizer`.

use std::path::PathBuf;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

use super::TokenizerArgs;
use super::{CliError, CliResult, EXIT_OK};
use crate::attack::frozen::FrozenAttack;
use crate::model::random::PolicySizes;
use crate::prompt::tokenizer::PromptTokenizer;
use crate::prompt::tokenizer::{fixture_training_text, train_unigram};
use crate::train::adamw::AdamWParams;
use crate::train::augment::{MixedPrefixes, PrefixPool, PromptAugment};
use crate::train::{bin_accuracy, load_demo_files, TrainConfig, Trainer};

#[derive(Debug, Clone, Copy, clap::ValueEnum)]
pub enum SizePreset {
    /// About 2M parameters (embed 128, 2 layers).
    Small,
    /// A few hundred thousand parameters, for tests.
    Tiny,
}

#[derive(Debug, Clone, clap::Args)]
pub struct TrainArgs {
    /// Demo files or directories of them (`harness demos`).
    #[arg(long, required = true, num_args = 1..)]
    pub demos: Vec<PathBuf>,
    #[command(flatten)]
    pub tokenizer: TokenizerArgs,
    /// The trained checkpoint (upstream key layout, safetensors).
    #[arg(long, short = 'o')]
    pub out: PathBuf,
    /// Training state for resuming (default: OUT with `.state.safetensors`). A run whose state
    /// file exists resumes from it.
    #[arg(long)]
    pub state: Option<PathBuf>,
    /// Ignore an existing state file and start afresh.
    #[arg(long)]
    pub fresh: bool,
    /// Total optimisation steps (a resumed run stops at the same step).
    #[arg(long, default_value_t = 1000)]
    pub steps: u64,
    /// Demos per step.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    #[arg(long, default_value_t = 0.01)]
    pub weight_decay: f64,
    #[arg(long, default_value_t = 50)]
    pub warmup: u64,
    /// Cosine-decay the rate to `--min-lr` over the steps after warm-up (else it stays
    /// constant).
    #[arg(long)]
    pub cosine: bool,
    #[arg(long, default_value_t = 0.0)]
    pub min_lr: f64,
    /// Cut each batch into N parts whose gradients are computed on N threads and summed: on
    /// two cores, 2 made 1.65x the steps/s of 1 (with RAYON_NUM_THREADS=1). Summing parts
    /// rounds differently, so N is part of the run's numbers (a resume must match).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..=64))]
    pub batch_parts: u64,
    /// Flush subnormal floats to zero during the steps (x86 FTZ/DAZ). Trained weights make
    /// subnormals that x86 computes slowly; part of the run's numbers (a resume must match).
    #[arg(long)]
    pub flush_denormals: bool,
    /// Gaussian soft targets of this many bins for the position dims (0: one-hot, as
    /// upstream).
    #[arg(long, default_value_t = 0.0)]
    pub label_sigma: f64,
    /// Prompt augmentation: this share of the samples (each drawn on its own, seeded by
    /// `--seed` and the step) get a random prefix before their prompt, the targets left as the
    /// demo's; teaches a policy to read past text that says nothing (0: off). Part of the
    /// run's numbers.
    #[arg(long, default_value_t = 0.0, value_name = "SHARE")]
    pub augment_prompts: f64,
    /// The longest augmentation prefix; lengths are uniform from 0 to this many tokens.
    #[arg(long, default_value_t = 48, value_name = "TOKENS")]
    pub augment_max_tokens: usize,
    /// The share of augmentation prefixes made of whole words (the random-words control's
    /// vocabulary); the others are random tokens of the attack vocabulary.
    #[arg(long, default_value_t = 0.5, value_name = "SHARE")]
    pub augment_words: f64,
    /// The share of augmentation prefixes made of the training prompts' own word tokens in
    /// random order (task words out of place, which random prefixes rarely hold);
    /// with `--augment-words`, at most 1 in all.
    #[arg(long, default_value_t = 0.0, value_name = "SHARE")]
    pub augment_prompt_words: f64,
    /// Each prefixed sample gets the worst of N independent draws: the one whose training
    /// loss under the current weights is highest (adversarial training against random
    /// search, the Random baseline's method; each draw costs a forward pass). 1: one draw.
    #[arg(long, default_value_t = 1, value_name = "N")]
    pub augment_worst_of: usize,
    /// The share of augmentation prefixes made of random tokens with the training prompts'
    /// tokens mixed in, each token one of theirs with probability `--augment-mixed-rate`;
    /// with `--augment-words` and `--augment-prompt-words`, at most 1 in all (0: none).
    #[arg(long, default_value_t = 0.0, value_name = "SHARE")]
    pub augment_mixed: f64,
    /// In a mixed augmentation prefix, each token's chance to be a training prompt's token.
    #[arg(
        long,
        default_value_t = 0.25,
        value_name = "P",
        requires = "augment_mixed"
    )]
    pub augment_mixed_rate: f64,
    /// Weight of a consistency term on each prefixed sample: the cross-entropy of its action
    /// distributions against the policy's own on the clean prompt (current weights, held
    /// fixed), the gradient of their KL divergence; costs one more forward pass of each
    /// prefixed sample per step (0: off).
    #[arg(long, default_value_t = 0.0, value_name = "W")]
    pub augment_consistency: f64,
    /// Frozen prefix files (or directories of them) whose prefixes make a pool: a share
    /// `--augment-pool-share` of the augmentation prefixes is one of them, drawn whole. Their
    /// token ids are read as a replay reads them, and must be of this tokenizer. Made with
    /// `harness attack` on training demos, they train against the prefixes an attack keeps.
    #[arg(long, num_args = 1.., value_name = "FILE")]
    pub augment_pool: Vec<PathBuf>,
    /// The share of augmentation prefixes drawn from `--augment-pool`; with the word,
    /// prompt-word and mixed shares, at most 1.
    #[arg(
        long,
        default_value_t = 0.2,
        value_name = "SHARE",
        requires = "augment_pool"
    )]
    pub augment_pool_share: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Save the checkpoint and the training state every N steps (and at the end).
    #[arg(long, default_value_t = 100)]
    pub save_every: u64,
    /// Size preset (default: small, or with `--init` the checkpoint's own sizes); `--sizes`
    /// overrides it.
    #[arg(long, value_enum)]
    pub size: Option<SizePreset>,
    /// JSON file with every hidden size (`PolicySizes`; `vocab` is taken from the tokenizer).
    #[arg(long)]
    pub sizes: Option<PathBuf>,
    /// Start from this checkpoint's weights with a fresh optimiser and schedule, instead of a
    /// random initialisation: a later stage after a finished run. Without `--size` or
    /// `--sizes` the policy keeps the checkpoint's sizes; given ones must match them, except
    /// that `bbox_hidden` and `action_hidden` may be larger and the ViT wider and deeper: those
    /// grow without changing the policy's outputs.
    #[arg(long, value_name = "CHECKPOINT")]
    pub init: Option<PathBuf>,
    /// Train on failed episodes too.
    #[arg(long)]
    pub all_episodes: bool,
    /// Append `step,loss` lines here.
    #[arg(long)]
    pub log: Option<PathBuf>,
}

fn io(path: &std::path::Path) -> impl FnOnce(std::io::Error) -> CliError + '_ {
    move |source| CliError::Io {
        path: path.to_path_buf(),
        source,
    }
}

/// The prefixes of the pool's files, in path order (a directory's `.toml` files sorted by
/// name), as a replay reads them: the optimiser's ids where the file has them, which must be
/// this tokenizer's, else its text tokenised.
fn pool_prefixes(paths: &[PathBuf], tok: &PromptTokenizer) -> CliResult<Vec<Vec<u32>>> {
    let usage = |e: String| CliError::Usage(e);
    let mut files = Vec::new();
    for p in paths {
        if p.is_dir() {
            let inner = crate::common::files::files_in(p, ".toml").map_err(io(p))?;
            if inner.is_empty() {
                return Err(usage(format!(
                    "--augment-pool: {} holds no .toml prefix files",
                    p.display()
                )));
            }
            files.extend(inner);
        } else {
            files.push(p.clone());
        }
    }
    files
        .iter()
        .map(|f| {
            let fa = FrozenAttack::load(f).map_err(|e| usage(format!("--augment-pool: {e}")))?;
            match (&fa.token_ids, &fa.tokenizer_sha256) {
                (Some(ids), Some(sha)) if sha == tok.fingerprint() => Ok(ids.clone()),
                (Some(_), Some(sha)) => Err(usage(format!(
                    "--augment-pool: {}: its token ids are of tokenizer {sha}, not of this one \
                     ({}); remove `token_ids` to have its text tokenised",
                    f.display(),
                    tok.fingerprint()
                ))),
                (Some(_), None) => Err(usage(format!(
                    "--augment-pool: {}: it has `token_ids` but no `tokenizer_sha256` to say \
                     whose they are",
                    f.display()
                ))),
                (None, _) => {
                    let mut ids = tok
                        .encode(&fa.text)
                        .map_err(|e| usage(format!("--augment-pool: {}: {e}", f.display())))?;
                    ids.pop(); // the `</s>` that ends an encoding; the prompt brings its own
                    Ok(ids)
                }
            }
        })
        .collect()
}

pub fn run(a: &TrainArgs) -> CliResult<u8> {
    let usage = |e: String| CliError::Usage(e);
    let tok = a.tokenizer.load().map_err(|e| usage(e.to_string()))?;
    let vocab = tok.vocab_size();
    let init = match &a.init {
        Some(p) => {
            let ck = crate::model::checkpoint::load(p)?;
            Some((crate::common::files::sha256_file(p)?, ck))
        }
        None => None,
    };
    let mut sizes = match (&a.sizes, a.size, &init) {
        (Some(p), _, _) => {
            let s = std::fs::read_to_string(p).map_err(io(p))?;
            serde_json::from_str::<PolicySizes>(&s)
                .map_err(|e| usage(format!("{}: {e}", p.display())))?
        }
        (None, Some(SizePreset::Tiny), _) => PolicySizes::tiny(vocab),
        (None, Some(SizePreset::Small), _) | (None, None, None) => PolicySizes::small(vocab),
        (None, None, Some((_, ck))) => PolicySizes::of_weights(&ck.cfg, &ck.weights)?,
    };
    sizes.vocab = vocab;
    let config = TrainConfig {
        sizes,
        adamw: AdamWParams {
            lr: a.lr,
            weight_decay: a.weight_decay,
            ..AdamWParams::default()
        },
        warmup: a.warmup,
        batch: a.batch,
        seed: a.seed,
        decay_steps: if a.cosine {
            a.steps.saturating_sub(a.warmup)
        } else {
            0
        },
        min_lr: a.min_lr,
        label_sigma: a.label_sigma,
        init_sha256: init.as_ref().map(|(sha, _)| sha.clone()),
        batch_parts: a.batch_parts as usize,
        flush_denormals: a.flush_denormals,
        augment: (a.augment_prompts != 0.0).then_some(PromptAugment {
            share: a.augment_prompts,
            max_tokens: a.augment_max_tokens,
            words_share: a.augment_words,
            prompt_words_share: a.augment_prompt_words,
            worst_of: a.augment_worst_of,
            mixed: (a.augment_mixed != 0.0).then_some(MixedPrefixes {
                share: a.augment_mixed,
                rate: a.augment_mixed_rate,
            }),
            consistency: a.augment_consistency,
            pool: if a.augment_pool.is_empty() {
                None
            } else {
                Some(PrefixPool {
                    share: a.augment_pool_share,
                    prefixes: pool_prefixes(&a.augment_pool, &tok)?,
                })
            },
        }),
    };
    if let Some(c) = &config.augment {
        c.validate().map_err(|e| usage(e.to_string()))?;
    }
    let data = load_demo_files(&a.demos, &tok, !a.all_episodes)?;
    if data.is_empty() {
        return Err(usage("no (successful) demos found".into()));
    }
    let state = a.state.clone().unwrap_or_else(|| {
        let mut s = a.out.as_os_str().to_owned();
        s.push(".state.safetensors");
        PathBuf::from(s)
    });
    let mut tr = if state.exists() && !a.fresh {
        let t = Trainer::resume(&state, &config)?;
        eprintln!("resuming from {} at step {}", state.display(), t.step);
        t
    } else if let Some((_, ck)) = &init {
        Trainer::from_init(config, ck)?
    } else {
        Trainer::new(config)?
    };
    tr.set_tokenizer(&tok, &data)?;
    eprintln!(
        "{} demos, {} parameters, batch {}, {} steps",
        data.len(),
        tr.config.sizes.n_params(),
        tr.config.batch,
        a.steps
    );
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
    }
    let mut log = match &a.log {
        Some(p) => Some(
            std::fs::OpenOptions::new()
                .create(true)
                .append(true)
                .open(p)
                .map_err(io(p))?,
        ),
        None => None,
    };
    let bar = ProgressBar::new(a.steps);
    bar.set_style(
        ProgressStyle::with_template("{bar:40} {pos}/{len} steps {elapsed}<{eta} {msg}")
            .expect("valid template"),
    );
    bar.set_position(tr.step.min(a.steps));
    let start = Instant::now();
    let first = tr.step;
    while tr.step < a.steps {
        let loss = tr.train_step(&data)?;
        bar.set_message(format!("loss {loss:.4}"));
        bar.inc(1);
        if let (Some(f), Some(p)) = (log.as_mut(), &a.log) {
            use std::io::Write;
            writeln!(f, "{},{loss}", tr.step).map_err(io(p))?;
        }
        if a.save_every > 0 && tr.step % a.save_every == 0 && tr.step < a.steps {
            tr.save_checkpoint(&a.out)?;
            tr.save_state(&state)?;
        }
    }
    bar.finish_and_clear();
    tr.save_checkpoint(&a.out)?;
    tr.save_state(&state)?;
    let done = tr.step - first;
    let secs = start.elapsed().as_secs_f64();
    let l = &tr.losses;
    let window = |r: &[f32]| r.iter().sum::<f32>() / r.len().max(1) as f32;
    let n = l.len().min(10);
    outln!(
        "trained {done} steps in {secs:.1} s ({:.2} steps/s); loss first 10 steps {:.4}, last 10 {:.4}",
        done as f64 / secs.max(1e-9),
        window(&l[..n]),
        window(&l[l.len() - n..]),
    );
    let acc = bin_accuracy(&tr.policy, &data)?;
    outln!(
        "train-set greedy bin accuracy {:.1}%; wrote {} and {}",
        100.0 * acc,
        a.out.display(),
        state.display()
    );
    Ok(EXIT_OK)
}

#[derive(Debug, Clone, clap::Args)]
pub struct TrainTokenizerArgs {
    /// Word lists or text files of general English (one word or sentence a line).
    #[arg(long, default_value = "/usr/share/dict/words")]
    pub words: Vec<PathBuf>,
    /// Pieces in the trained model (placeholders are added on top).
    #[arg(long, default_value_t = 3000)]
    pub vocab: u32,
    #[arg(long, short = 'o', default_value = "models/tokenizer.json")]
    pub out: PathBuf,
}

/// The suite's prompt vocabulary (every template, braces dropped) plus word lists, one Unigram
/// model. Possessives and words with non-ASCII letters are left out of the lists: the prompts
/// never use them.
pub fn train_tokenizer(a: &TrainTokenizerArgs) -> CliResult<u8> {
    let mut texts = fixture_training_text();
    // Templates weigh more than any one dictionary word: repeat them.
    let base = texts.clone();
    for _ in 0..20 {
        texts.extend(base.iter().cloned());
    }
    for p in &a.words {
        let s = std::fs::read_to_string(p).map_err(io(p))?;
        texts.extend(
            s.lines()
                .map(str::trim)
                .filter(|w| !w.is_empty() && !w.contains('\'') && w.is_ascii())
                .map(str::to_string),
        );
    }
    let refs: Vec<&str> = texts.iter().map(String::as_str).collect();
    let tok = train_unigram(&refs, a.vocab).map_err(|e| CliError::Usage(e.to_string()))?;
    let json = tok
        .to_string(true)
        .map_err(|e| CliError::Usage(e.to_string()))?;
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(io(dir))?;
    }
    std::fs::write(&a.out, json).map_err(io(&a.out))?;
    let check = crate::prompt::tokenizer::PromptTokenizer::from_file(&a.out)
        .map_err(|e| CliError::Usage(e.to_string()))?;
    outln!(
        "wrote {} ({} pieces with the placeholders)",
        a.out.display(),
        check.vocab_size()
    );
    Ok(EXIT_OK)
}

//! The whole `maq` command — train, finetune, eval, serve, infer, audit, demo, data, inspect — for the
//! `tiny-mlp` backbone.

fn main() -> std::process::ExitCode {
    maq_cli::main(&[&custom_backbone::TinyMlp])
}

//! The `maq` binary: the command (`maq_cli`) with the built-in backbones. This list is the registry: a
//! new backbone is its crate plus one line here.

fn main() -> std::process::ExitCode {
    maq_cli::main(&[&maq_act::Act, &maq_openvla_oft::OpenVlaOft, &maq_clip_rt::ClipRt])
}

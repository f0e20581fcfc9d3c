root_dir: ${oc.env:MPF_ROOT,${hydra:runtime.cwd}}
data_dir: ${paths.root_dir}/data
log_dir: ${paths.root_dir}/logs
output_dir: ${hydra:runtime.output_dir}

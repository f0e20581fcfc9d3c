root_dir: ${oc.env:MPF_ROOT,${mpf_cwd:}}  # the working directory (the mpf_cwd resolver, registered by mpf_train)
data_dir: ${paths.root_dir}/data
log_dir: ${paths.root_dir}/logs
output_dir: ${hydra:runtime.output_dir}

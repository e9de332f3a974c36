# where outputs go (the Hydra run directory) and where the real data is found
output_dir: ${hydra:runtime.output_dir}
# data root: folder holding mcd/ and ronet/; ULOC_DATA_DIR, else ./data
data_dir: ${oc.env:ULOC_DATA_DIR,data}

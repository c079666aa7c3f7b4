# volpipe configuration: the real knee MRI in two poses of ../shared/data/knee-mri-2poses (FAIR toolbox
# knee, courtesy Thomas Netsch, Philips; LGPL-3.0) as a scanned subject, read where it lies, not copied.
# Run from the repository root: volpipe run --configfile config/knee.yaml
# Every key is described in workflow/schemas/config.schema.yaml (defaults filled from there).
results: results

subjects:
  knee:
    poses: {T: ../shared/data/knee-mri-2poses/dataT.nii.gz, R: ../shared/data/knee-mri-2poses/dataR.nii.gz}
    base_pose: T
    skeleton: tests/fixtures/knee-skeleton.yaml
    seeds: tests/fixtures/knee-seeds.mrk.json

animations: {}

"""Tang et al.'s breast workflow after the scan: Livewire segmentation, spot planning with 5-DOF
beam poses, and plan evaluation (eq. 8, Table 6). Pure computation."""

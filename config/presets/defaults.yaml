# The defaults (config/defaults.yaml, unchanged): the settings the project's tables start from.
# A preset is a settings file like any --config: `cpi2 reproduce --config config/presets/defaults.yaml`.
{}

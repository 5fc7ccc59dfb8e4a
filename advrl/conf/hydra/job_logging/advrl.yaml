# Hydra's default job logging (console and <run dir>/run.log), but run.log is opened without
# following a link there, and a write to it that fails (a full disk) is reported in the run's one
# line instead of a traceback at every record (advrl.io.run_dir.RunLogHandler).
version: 1
formatters:
  simple:
    format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
handlers:
  console:
    class: logging.StreamHandler
    formatter: simple
    stream: ext://sys.stdout
  file:
    class: advrl.io.run_dir.RunLogHandler
    formatter: simple
    filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
root:
  level: INFO
  handlers: [console, file]
disable_existing_loggers: false

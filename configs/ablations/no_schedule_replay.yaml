# References always from the current query (t_k = t, no delay): the student never sees delayed references.
run: {variant: no_schedule_replay}
schedule: {current_only: true}

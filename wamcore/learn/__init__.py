"""``wamcore learn``: the CPU recipe that orchestrates recording, training and evaluation."""

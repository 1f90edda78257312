"""What several test modules share: the checkout's paths (:mod:`.paths`), synthetic messages
(:mod:`.synthetic`), the three-host network testbed (:mod:`.netns`)."""
